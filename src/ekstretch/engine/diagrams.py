"""The protocols' state diagrams, generated from their declared transition tables.

``python -m ekstretch.engine.diagrams`` prints the Markdown section of docs/engine.md that
shows them (a test checks the docs hold exactly this text).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ekstretch.engine.machine import Machine


def protocols() -> dict[str, type[Machine]]:
    """Protocol name → its Machine class."""
    from ekstretch.protocols.sort import SortProtocol
    from ekstretch.protocols.stretch import StretchProtocol
    from ekstretch.protocols.trap import TrapProtocol

    return {"trap": TrapProtocol, "stretch": StretchProtocol, "sort": SortProtocol}


def markdown() -> str:
    """One fenced Mermaid diagram per protocol."""
    parts = []
    for name, cls in protocols().items():
        parts.append(f"### {name}\n\n```mermaid\n{cls.diagram()}\n```\n")
    return "\n".join(parts)


if __name__ == "__main__":  # pragma: no cover
    print(markdown(), end="")
