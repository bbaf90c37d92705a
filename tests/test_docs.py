"""Every Python code block of README.md and docs/ runs as written.

The blocks of one page run in page order in one namespace, in an empty working
directory, so a page reads (and runs) like a script. A block that is a fragment
on purpose has the line ``<!-- skip-test: why -->`` right before its fence; it is
reported as skipped with that reason. Bash and plain blocks are not run. A page
whose block needs the module of an extra that ``all`` leaves out (:obj:`EXTRA_MODULES`)
is skipped from that block on where the extra is not installed.
"""

import glob
import os.path as osp
import re
import subprocess
import sys
from typing import List, NamedTuple, Optional

import pytest

REPO = osp.dirname(osp.dirname(osp.abspath(__file__)))
PYTHON_INFO = ("python", "py")
SKIP = re.compile(r"^<!--\s*skip-test:?(.*?)-->\s*$")
FENCE = re.compile(r"^(\s*)(```+)\s*([^`\s]*)")


class Block(NamedTuple):
    page: str  # relative to the repository
    line: int  # the 1-based line of the first code line
    code: str
    skip: Optional[str]  # the reason, or None


def read_blocks(path: str) -> List[Block]:
    r"""The Python blocks of one Markdown file."""
    page = osp.relpath(path, REPO)
    with open(path) as f:
        lines = f.read().split("\n")
    blocks, i = [], 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if not fence:
            i += 1
            continue
        indent, ticks, info = fence.groups()
        end = i + 1
        while end < len(lines) and lines[end].strip() != ticks:
            end += 1
        if end == len(lines):
            raise ValueError(f"{page}:{i + 1}: code block without a closing fence")
        if info.lower() in PYTHON_INFO:
            previous = next((lines[k].strip() for k in range(i - 1, -1, -1) if lines[k].strip()), "")
            marker = SKIP.match(previous)
            skip = None
            if marker:
                skip = marker.group(1).strip()
                if not skip:
                    raise ValueError(f"{page}:{i + 1}: skip-test marker without a reason")
            code = "\n".join(line[len(indent) :] for line in lines[i + 1 : end])
            blocks.append(Block(page, i + 2, code, skip))
        i = end + 1
    return blocks


PAGES = sorted([osp.join(REPO, "README.md")] + glob.glob(osp.join(REPO, "docs", "**", "*.md"), recursive=True))
BLOCKS = {osp.relpath(p, REPO): read_blocks(p) for p in PAGES}
PAGES_WITH_CODE = [page for page, blocks in BLOCKS.items() if blocks]
SKIPPED = [b for blocks in BLOCKS.values() for b in blocks if b.skip]
#: Top-level modules of the extras that ``all`` leaves out -> what to install.
EXTRA_MODULES = {"commonroad": "commonroad-io (the commonroad extra)"}


def run_page(blocks: List[Block]) -> dict:
    namespace = {"__name__": "__docs__"}
    for block in blocks:
        if block.skip is None:
            # blank lines in front: a traceback names the Markdown file's own line
            code = compile("\n" * (block.line - 1) + block.code, block.page, "exec")
            exec(code, namespace)
    return namespace


@pytest.mark.parametrize("page", PAGES_WITH_CODE)
def test_code_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # blocks that write files write them here
    monkeypatch.setenv("MPLBACKEND", "Agg")
    run_page_or_skip(page, BLOCKS[page])


def run_page_or_skip(page: str, blocks: List[Block]) -> dict:
    try:
        return run_page(blocks)
    except ModuleNotFoundError as e:
        top = (e.name or "").split(".")[0]
        if top not in EXTRA_MODULES:
            raise
        pytest.skip(f"{page}: a block needs {EXTRA_MODULES[top]}, which is not installed")


def test_a_block_needing_a_left_out_extra_skips(monkeypatch):
    monkeypatch.setitem(sys.modules, "commonroad", None)  # import fails as if not installed
    blocks = [Block("page.md", 1, "x = 1", None), Block("page.md", 3, "import commonroad", None)]
    with pytest.raises(pytest.skip.Exception, match=r"page.md: a block needs commonroad-io \(the commonroad extra\)"):
        run_page_or_skip("page.md", blocks)
    with pytest.raises(ModuleNotFoundError):  # any other missing module fails
        run_page_or_skip("page.md", [Block("page.md", 1, "import no_such_module_here", None)])


@pytest.mark.parametrize("block", SKIPPED, ids=[f"{b.page}:{b.line}" for b in SKIPPED])
def test_skipped_block(block):
    pytest.skip(f"{block.page}:{block.line}: {block.skip}")


def test_blocks_are_found_and_markers_read(tmp_path):
    assert "README.md" in PAGES_WITH_CODE and "docs/layers.md" in PAGES_WITH_CODE
    page = tmp_path / "page.md"
    page.write_text(
        "text\n\n```python\nx = 1\n```\n\n<!-- skip-test: needs a GPU -->\n```python\n"
        "x = 2\n```\n```bash\nls\n```\n  ```py\n  y = x\n  ```\n"
    )
    blocks = read_blocks(str(page))
    assert [(b.line, b.code, b.skip) for b in blocks] == [
        (4, "x = 1", None),
        (9, "x = 2", "needs a GPU"),
        (15, "y = x", None),
    ]
    assert run_page(blocks)["y"] == 1
    page.write_text("<!-- skip-test -->\n```python\nx = 1\n```\n")
    with pytest.raises(ValueError, match="skip-test marker without a reason"):
        read_blocks(str(page))


def test_a_failing_block_names_its_page_and_line(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# title\n\n```python\nx = 1\ny = undefined_name\n```\n")
    with pytest.raises(NameError) as info:
        run_page(read_blocks(str(page)))
    assert info.traceback[-1].lineno + 1 == 5  # pytest's line numbers are 0-based


def test_docs_build_warning_free_with_rendered_math_and_references(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    pytest.importorskip("furo")
    out = tmp_path / "html"
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "-q", "docs", str(out)], cwd=REPO, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr[-3000:]
    # reST markup of the docstrings, or Markdown math and MkDocs admonitions, left as text
    literal = re.compile(r"\.\. [a-z-]+::|:(?:class|obj|meth|func|math|mod|attr|data|exc):`|\$\$|^!!! ", re.MULTILINE)
    pages = glob.glob(str(out / "**" / "*.html"), recursive=True)
    assert len(pages) > 10
    found = {osp.relpath(p, out): literal.findall(open(p).read()) for p in pages}
    assert {page: hits for page, hits in found.items() if hits} == {}
    math = 'class="math notranslate nohighlight"'
    nn_page = (out / "api" / "nn.html").read_text()
    assert nn_page.count(math) > 10  # the layers' equations and shapes
    assert '<p class="rubric">Shapes</p>' in nn_page
    assert 'href="#pyg_gorela.nn.HeteroHMP"' in nn_page  # a :class: role became a link
    # a name as the package exports it links to its module's description
    assert 'href="../data.html#pyg_gorela.data.lane_graph.build_lane_graph"' in nn_page
    assert (out / "layers.html").read_text().count(math) > 10  # $...$ and $$...$$ of the Markdown
    assert 'href="benchmarks.html#torch-compile-of-the-whole-model"' in (out / "deploy.html").read_text()
