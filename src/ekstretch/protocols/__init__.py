"""The experiment protocols, each a declared state machine on the run engine.

:mod:`.trap` (search → capture → hold), :mod:`.stretch` (high-throughput stretching),
:mod:`.sort` (stretch, classify, move to an outlet), :mod:`.calibrate` (stagnation point,
strain rate and drift per volt); with :mod:`.phases` (the molecule phases that stretch and sort
compose), :mod:`.follow` (finding and following one object),
:mod:`.classify` (the sort's classifiers), :mod:`.relaxation` (the coil's equilibrium
reference of ``--equilibrate auto``) and :mod:`.backend` (the twin or real hardware).

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["backend", "calibrate", "classify", "follow", "phases", "relaxation", "sort",
           "stretch", "trap"]
