"""Griffe extension for the API reference: render the package's docstrings as written.

The docstrings are prose with doctest examples and Sphinx roles. This extension fences each
run of doctest lines (``>>>`` and its ``...`` / output lines) as a ``pycon`` code block and turns
``:class:`~a.b.C``` (and ``:func:``, ``:mod:``, ``:data:``, ``:meth:``, ``:attr:``) into a code span,
so that Markdown neither mistakes ``observations[agent]`` for a link nor prints the roles.
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:class|func|mod|data|meth|attr|obj|exc):`(~?)([^`]+)`")


def _role(match: re.Match) -> str:
    tilde, target = match.groups()
    return f"`{target.rsplit('.', 1)[-1] if tilde else target}`"


def fence_doctests(text: str) -> str:
    """``text`` with each doctest run fenced as ``pycon`` and Sphinx roles made code spans."""
    out: list[str] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith(">>>"):
            indent = line[: len(line) - len(line.lstrip())]
            out.append(f"{indent}```pycon")
            while i < len(lines) and lines[i].strip() and lines[i].startswith(indent):
                out.append(lines[i])
                i += 1
            out.append(f"{indent}```")
            continue
        out.append(_ROLE.sub(_role, line))
        i += 1
    return "\n".join(out)


class DocstringsAsWritten(griffe.Extension):
    """Applies :func:`fence_doctests` to every docstring griffe loads."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = fence_doctests(obj.docstring.value)
