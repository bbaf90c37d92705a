"""Sphinx configuration: `sphinx-build -W docs docs/_build/html` (README, Tests).

The pages are Markdown (MyST); the API reference comes from the docstrings, which
follow PyTorch Geometric's style (Google sections with reST markup inside) and are
read by autodoc and napoleon as they are. The build fetches nothing: no
intersphinx; MathJax is loaded by the browser.
"""

import dataclasses
import importlib
import inspect
import os.path as osp
import sys

# the package of this tree, not an installed copy
sys.path.insert(0, osp.dirname(osp.dirname(osp.abspath(__file__))))

import pyg_gorela  # noqa: E402

project = "pyg-gorela"
author = "pyg-gorela developers"
copyright = "pyg-gorela developers"
version = release = pyg_gorela.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]

exclude_patterns = ["_build"]

# Markdown: $...$ / $$...$$ math (amsmath environments too) and heading anchors
# for links such as [Data](data.md#bad-inputs).
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 3

# The API reference: a class's docstring and its __init__'s arguments together,
# members in source order, with their bases.
autoclass_content = "both"
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "signature"
# a method without a docstring of its own (Lightning's hooks) is not documented
autodoc_inherit_docstrings = False
add_module_names = False

napoleon_google_docstring = True
napoleon_numpy_docstring = False
# PyG's "Shapes:" section: a heading with the list under it.
napoleon_custom_sections = ["Shapes"]

html_theme = "furo"
html_title = "pyg-gorela"


def _skip_namedtuple_fields(app, what, name, obj, skip, options):
    # a NamedTuple's fields are described in its "Attributes:" section; their
    # generated docstrings ("Alias for field number 0") would describe them twice
    if (getattr(obj, "__doc__", None) or "").startswith("Alias for field number"):
        return True
    return None


def _factory_defaults(app, what, name, obj, options, signature, return_annotation):
    # A dataclass field with a default_factory shows as `=<factory>`, which is no
    # Python: Sphinx would print the whole signature unparsed. Name the factory.
    if not signature or "<factory>" not in signature or not dataclasses.is_dataclass(obj):
        return None
    for f in dataclasses.fields(obj):
        if f.init and f.default_factory is not dataclasses.MISSING:
            factory = getattr(f.default_factory, "__name__", "<lambda>")
            signature = signature.replace("<factory>", "..." if factory == "<lambda>" else f"{factory}()", 1)
    return signature, return_annotation


def _find(name):
    r"""The object named ``name`` (``pyg_gorela.data.build_scene_graph``), or None."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for part in parts[i:]:
                obj = getattr(obj, part)
        except AttributeError:
            return None
        return obj
    return None


def _link_public_names(app, env, node, contnode):
    # The API pages document most objects in their modules
    # (pyg_gorela.data.scene_graph.build_scene_graph); docstrings name them as
    # the package exports them (pyg_gorela.data.build_scene_graph). Link such a
    # name to the documented object it is.
    target = node.get("reftarget", "")
    if node.get("refdomain") != "py" or not target.startswith("pyg_gorela."):
        return None
    obj = _find(target)
    if obj is None:
        return None
    last = "." + target.rsplit(".", 1)[1]
    domain = env.get_domain("py")
    for name, entry in domain.objects.items():
        if name == target or not name.endswith(last) or entry.aliased:
            continue
        other = _find(name)
        if other is obj or (inspect.ismethod(obj) and other == obj):
            return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], name, node, contnode)
    return None


def setup(app):
    app.connect("autodoc-skip-member", _skip_namedtuple_fields)
    app.connect("autodoc-process-signature", _factory_defaults)
    app.connect("missing-reference", _link_public_names)
