"""Instrument hardware behind two small interfaces: a camera and a two-channel voltage output.

:mod:`.base` (the ``Camera`` and ``VoltageOutput`` protocols, ``Frame``, the voltage checks),
:mod:`.profile` (hardware profiles in TOML), :mod:`.micromanager` (cameras through
pymmcore-plus), :mod:`.mm_output` and :mod:`.nidaq` (electrode voltages through Micro-Manager DA
devices or NI-DAQmx), :mod:`.sim` and :mod:`.twin_device` (the digital twin as a backend and as
a Micro-Manager device). Voltage limits are validated before hardware is touched; outputs go to
0 V on every exit path.

Public: the modules listed in ``__all__`` (import them by name; nothing is loaded here, so that
the optional hardware packages are imported only by the backend in use).
"""

__all__ = ["base", "micromanager", "mm_output", "nidaq", "profile", "sim", "twin_device"]
