"""Analysis of recorded runs and of any position trace: the numbers and figures of the paper.

Pure cores (arrays in, numbers out): :mod:`.theory` (exact theory of the camera feedback trap),
:mod:`.trap_stats` (RMS, Gaussian width, stiffness, escapes), :mod:`.spectra` (power spectra and
the delayed damped-oscillator fits), :mod:`.stretching` (extension statistics, conformations),
:mod:`.relaxation` (when a trapped molecule has relaxed),
:mod:`.fitting` (the one fit-result type). On datasets: :mod:`.datasets` (load a run folder or a
trajectory table), :mod:`.traces` (any trace from any setup), :mod:`.summary` (the one summary
of a run, a module per run kind: summary.json and the full analysis), :mod:`.report` (the HTML
report) and
:mod:`.figures` (the paper's figures).

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["datasets", "figures", "fitting", "relaxation", "report", "spectra", "stretching",
           "summary", "theory", "traces", "trap_stats"]
