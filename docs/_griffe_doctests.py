"""Griffe extension of the API site (mkdocs.yml, mkdocstrings ``extensions``): doctest
examples render as Python code, Sphinx roles as code spans.

The docstrings hold their examples as doctest blocks (``>>>`` lines and the expected
output, ended by a blank line), under ``Example:`` (an admonition for griffe's Google
parser, whose content is Markdown), ``Example (what it shows):`` or in the text. Markdown
would read ``>>>`` as nested quotes and ``[a][b]`` in an output as a link, so each block
becomes a fenced ``pycon`` block, and ``Example (what):`` becomes ``Example:`` with "what"
as its first line. A Sphinx role such as ``:func:`x``` (``~a.b.x``: ``x``) becomes the code
span ``x``. The source docstrings (and so the doctests) are unchanged.
"""

from __future__ import annotations

import re

from griffe import Extension

_TITLED = re.compile(r"^(\s*)Examples?\s*\((.+)\):\s*$")
_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|attr|data|obj|exc|const):`(~?)([^`]+)`")


def _role(m: re.Match) -> str:
    return f"`{m.group(2).split('.')[-1] if m.group(1) else m.group(2)}`"


def strip_roles(text: str) -> str:
    """``:func:`x``` → ```x```, ``:class:`~a.B``` → ```B```."""
    return _ROLE.sub(_role, text)


def fence_doctests(text: str) -> str:
    """``text`` with every doctest block fenced as ``pycon`` (see the module docstring)."""
    lines, out, i = text.splitlines(), [], 0
    while i < len(lines):
        line = lines[i]
        titled = _TITLED.match(line)
        if titled:
            indent, what = titled.groups()
            out += [f"{indent}Example:", f"{indent}    {what}:"]
            i += 1
            continue
        stripped = line.lstrip()
        if stripped == ">>>" or stripped.startswith(">>> "):
            indent = line[: len(line) - len(stripped)]
            block = []
            while i < len(lines) and lines[i].strip() and lines[i].startswith(indent):
                block.append(lines[i])
                i += 1
            prev = out[-1] if out else ""
            if prev.strip() and len(prev) - len(prev.lstrip()) >= len(indent):
                out.append("")   # a fence does not interrupt a paragraph of the same level
            out += [f"{indent}```pycon", *block, f"{indent}```"]
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


class FenceDoctests(Extension):
    """Fence the doctest blocks and strip the roles of every docstring before it is parsed."""

    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = strip_roles(fence_doctests(obj.docstring.value))
