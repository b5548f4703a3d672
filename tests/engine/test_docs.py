"""docs/engine.md shows the state diagrams generated from the protocols' transition tables."""

from __future__ import annotations

from pathlib import Path

from ekstretch.engine.diagrams import markdown, protocols

DOC = Path(__file__).resolve().parents[2] / "docs" / "engine.md"


def test_state_diagrams_in_the_docs_are_the_generated_ones():
    text = DOC.read_text()
    a = text.index("<!-- BEGIN generated state diagrams -->\n") + len(
        "<!-- BEGIN generated state diagrams -->\n")
    b = text.index("<!-- END generated state diagrams -->")
    assert text[a:b] == markdown(), "run: python -m ekstretch.engine.diagrams"


def test_every_transition_target_is_a_state_and_every_state_reachable():
    for name, cls in protocols().items():
        states = set(cls.State)
        assert set(cls.TRANSITIONS) == states, name
        seen, todo = {cls.initial}, [cls.initial]
        while todo:
            for t in cls.TRANSITIONS[todo.pop()]:
                assert t in states, (name, t)
                if t not in seen:
                    seen.add(t)
                    todo.append(t)
        assert seen == states, (name, states - seen)
