"""Feedback control of the trap: the control laws and their tuning.

:mod:`.inputs` (:class:`~ekstretch.control.inputs.ControlInput`, what a law sees each frame),
:mod:`.controllers` (the paper's proportional law, the ``Controller`` interface and
``make_controller``), :mod:`.predictive` (the latency-compensating Kalman/deadbeat controller)
and :mod:`.tuning` (automatic tuning and the exact theory of the P trap). The laws are pure:
the run engine calls ``update`` once per frame; nothing here touches hardware.

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here).
"""

__all__ = ["controllers", "inputs", "predictive", "tuning"]
