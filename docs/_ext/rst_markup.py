"""A griffe extension: PyG-style reST markup in docstrings, rendered by MkDocs.

The docstrings follow PyTorch Geometric's style: Google sections (``Args:``,
``Returns:``) with reST markup inside. mkdocstrings renders docstring text as
Markdown, so before it parses a docstring this extension rewrites

- ``.. math::`` blocks to ``$$ ... $$`` (arithmatex; several equations or
  ``&`` alignment in one ``aligned`` environment) and ``:math:`x``` to ``$x$``;
- ``:class:``, ``:func:``, ``:meth:``, ``:obj:``, ``:attr:``, ``:mod:``,
  ``:data:``, ``:exc:`` roles to optional cross-references (a link where the
  target is documented on the site, code otherwise; ``~`` keeps the last name);
- ```text <url>`_`` links to Markdown links, ``.. code-block::`` to fences and
  ``.. note::`` / ``.. warning::`` / ``.. tip::`` / ``.. seealso::`` to admonitions.

The docstrings themselves stay as they are. Enabled in ``mkdocs.yml`` under
the python handler's ``extensions``.
"""

from __future__ import annotations

import html
import re
from typing import Any, List, Optional

import griffe

ROLE = re.compile(r":(?:py:)?(class|func|meth|obj|attr|mod|data|exc):`([^`]+)`")
MATH_ROLE = re.compile(r":math:`([^`]+)`")
LINK = re.compile(r"`([^`<]+?)\s*<(https?://[^>]+)>`__?", re.DOTALL)
DIRECTIVE = re.compile(r"^(\s*)\.\. (math|code-block|note|warning|tip|seealso)::\s*(.*?)\s*$")
# names written as literals, not API objects
LITERALS = {"None", "True", "False"}


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def _directive_body(lines: List[str], start: int, indent: int) -> int:
    r"""The index after the indented body that follows line ``start``."""
    end = start + 1
    while end < len(lines) and (not lines[end].strip() or _indent(lines[end]) > indent):
        end += 1
    while end > start + 1 and not lines[end - 1].strip():
        end -= 1
    return end


def convert_blocks(text: str) -> str:
    r"""``.. math::`` to arithmatex display math, ``.. code-block::`` to a fenced block."""
    lines = text.split("\n")
    out: List[str] = []
    i = 0
    while i < len(lines):
        match = DIRECTIVE.match(lines[i])
        if not match:
            out.append(lines[i])
            i += 1
            continue
        pad, kind, arg = match.group(1), match.group(2), match.group(3)
        end = _directive_body(lines, i, len(pad))
        body = [line.strip() for line in lines[i + 1 : end]]
        if kind == "math":
            equations, current = [], []
            for line in body + [""]:
                if line:
                    current.append(line)
                elif current:
                    equations.append(" ".join(current))
                    current = []
            if len(equations) > 1 or any("&" in e for e in equations):
                math = [r"\begin{aligned}", " \\\\\n".join(equations), r"\end{aligned}"]
            else:
                math = equations
            out += ["", pad + "$$"] + [pad + m for line in math for m in line.split("\n")] + [pad + "$$", ""]
        elif kind != "code-block":  # an admonition; its text may start on the directive's line
            text = ([arg] if arg else []) + [line.strip() for line in lines[i + 1 : end]]
            title = "See also" if kind == "seealso" else kind.capitalize()
            out += ["", f'{pad}!!! {"info" if kind == "seealso" else kind} "{title}"']
            out += [pad + "    " + t if t else "" for t in text] + [""]
        else:
            code = lines[i + 1 : end]
            while code and not code[0].strip():
                code.pop(0)
            inner = min((_indent(c) for c in code if c.strip()), default=len(pad))
            out += ["", pad + "```" + arg] + [pad + c[inner:] for c in code] + [pad + "```", ""]
        i = end
    return "\n".join(out)


def _resolve(name: str, obj: Optional[griffe.Object], loader: Optional[griffe.GriffeLoader]) -> str:
    r"""A full path for a name written relative to the documented object, where one exists."""
    if "." in name.lstrip(".") and not name.startswith("."):
        return name
    name = name.lstrip(".")
    scopes = []
    if obj is not None:
        scopes = [obj] + [p for p in (obj.parent, obj.module) if p is not None]
    for scope in scopes:
        candidate = f"{scope.path}.{name}"
        if loader is not None:
            try:
                loader.modules_collection[candidate]
            except (KeyError, ValueError):
                continue
            return candidate
    return name


def convert_roles(text: str, obj: Optional[griffe.Object] = None, loader: Optional[griffe.GriffeLoader] = None) -> str:
    r"""Inline reST: links, math and cross-reference roles."""
    text = LINK.sub(lambda m: f"[{' '.join(m.group(1).split())}]({m.group(2)})", text)
    text = MATH_ROLE.sub(lambda m: f"${m.group(1).strip()}$", text)

    def role(match: re.Match) -> str:
        target = match.group(2).strip()
        title = None
        explicit = re.match(r"^(.*?)\s*<([^>]+)>$", target)
        if explicit:
            title, target = explicit.group(1), explicit.group(2)
        short = target.startswith("~")
        target = target.lstrip("~")
        if title is None:
            title = target.rsplit(".", 1)[-1] if short else target
        if target in LITERALS or match.group(1) == "obj" and not re.match(r"^[\w.]+$", target):
            return f"`{title}`"
        identifier = _resolve(target.rstrip("()"), obj, loader)
        return f'<autoref identifier="{html.escape(identifier)}" optional><code>{html.escape(title)}</code></autoref>'

    return ROLE.sub(role, text)


def convert(text: str, obj: Optional[griffe.Object] = None, loader: Optional[griffe.GriffeLoader] = None) -> str:
    r"""A PyG-style docstring as Markdown that mkdocstrings and arithmatex render."""
    return convert_roles(convert_blocks(text), obj, loader)


class RstMarkup(griffe.Extension):
    r"""Rewrites every docstring with :func:`convert` once the object tree is complete."""

    def on_object(self, *, obj: griffe.Object, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = convert(obj.docstring.value, obj, loader)
