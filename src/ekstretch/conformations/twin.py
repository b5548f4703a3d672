"""Labelled twin data: the true chain behind every recorded frame of a stretch run.

A twin run (``ekstretch stretch`` on the simulator) records videos and tracked trajectories,
and per molecule which true object it was, but not the true bead positions frame by frame.
They are recovered here by running the same protocol on the same twin with a camera that, on
every frame, copies the bead positions of the DNA chains in view (nothing else changes: no
random number is drawn, no time is charged), so the run is bit-for-bit the one ``ekstretch
stretch`` makes with the same settings, seed and calibration.

* :func:`generate_run` — a new run (as ``ekstretch stretch --preset P --seed S --duration D
  --stretch-voltage V --calibration CAL``) with the truth written beside the data;
* :func:`replay_truth` — the truth of an existing single-session twin run, by replaying it
  from its ``run.json`` (settings, seed, calibration, protocol parameters) into a scratch
  folder; the replayed trajectories must equal the recorded ones, else :class:`ReplayError`.

Per molecule it writes (``molecules/mol_NNNNN/``)::

    truth_chain.parquet   frame, bead, x_um, y_um  (end of each exposure, relative to the
                          true stagnation point; the tracked object, nearest the tracked x, y)
    truth_labels.parquet  frame, t_s, object_id, label, contour_um, true_extension_um

(labels: :mod:`ekstretch.conformations.labels`). Cost: about the run's own simulation time
(≈ 4 s of CPU per T4 molecule on this machine), plus a calibration unless one is given.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.conformations.labels import chain_labels

TRUTH_CHAIN = "truth_chain.parquet"
TRUTH_LABELS = "truth_labels.parquet"


class ReplayError(RuntimeError):
    """A run cannot be replayed (not a single-session twin run, or the replay differs)."""


@dataclass
class ChainCapture:
    """Bead positions of every DNA chain in view, per frame number (µm, relative to the true
    stagnation point): ``frames[n] = [(object_id, contour_um, (N+1, 2) array), ...]``."""

    frames: dict[int, list[tuple[int, float, np.ndarray]]] = field(default_factory=dict)


class RecordingCamera:
    """The twin's camera; after each frame it copies the chains in (or near) the ROI into a
    :class:`ChainCapture`. Everything else is delegated unchanged."""

    def __init__(self, camera: Any, microscope: Any, capture: ChainCapture,
                 margin_um: float = 20.0) -> None:
        self._camera = camera
        self._mic = microscope
        self.capture = capture
        self._margin = margin_um

    def __getattr__(self, name: str) -> Any:
        return getattr(self._camera, name)

    def next_frame(self, timeout_s: float) -> Any:
        """The next frame of the wrapped camera; the chains in view are recorded."""
        fr = self._camera.next_frame(timeout_s)
        mic = self._mic
        x0, y0, w, h = fr.roi
        lo = mic.sensor_px_to_device(x0, y0)
        hi = mic.sensor_px_to_device(x0 + w, y0 + h)
        sx, sy = mic.stagnation_um
        m = self._margin
        held = []
        for oid, o in mic.objects.items():
            if o.kind != "dna":
                continue
            cx, cy = o.pos.mean(axis=0)
            if lo[0] - m <= cx <= hi[0] + m and lo[1] - m <= cy <= hi[1] + m:
                held.append((int(oid), float(o.contour_um), o.pos - (sx, sy)))
        self.capture.frames[int(fr.frame_number)] = held
        return fr


def _instrument_with_capture(settings: Any) -> tuple[Any, ChainCapture]:
    from ekstretch.protocols.backend import Instrument, make_instrument

    ins = make_instrument(settings, "sim")
    cap = ChainCapture()
    cam = RecordingCamera(ins.camera, ins.microscope, cap)
    return Instrument(cam, ins.output, ins.clock, ins.microscope), cap


def truth_tables(traj: pd.DataFrame, capture: ChainCapture) -> tuple[pd.DataFrame,
                                                                     pd.DataFrame]:
    """Per frame of a molecule's trajectory: the captured chain of the frame's ``true_id``
    (when the trajectory has it; else the one nearest the tracked position, µm) →
    ``(truth_chain, truth_labels)`` tables (frames without a chain in view are left
    out of both)."""
    chain_rows: list[pd.DataFrame] = []
    lab_rows: list[dict[str, Any]] = []
    chains, contours = [], []
    tids = traj["true_id"].to_numpy(float) if "true_id" in traj.columns else None
    for i, (fnum, t_s, x, y) in enumerate(zip(
            traj["frame"].to_numpy(int), traj["t_s"].to_numpy(float),
            traj["x_um"].to_numpy(float), traj["y_um"].to_numpy(float), strict=True)):
        held = capture.frames.get(int(fnum), [])
        if not held:
            continue
        if np.isfinite(x) and np.isfinite(y):
            d2 = [float(np.sum((p.mean(axis=0) - (x, y)) ** 2)) for _, _, p in held]
        else:  # not tracked in this frame: the nearest to the stagnation point
            d2 = [float(np.sum(p.mean(axis=0) ** 2)) for _, _, p in held]
        k = int(np.argmin(d2))
        if tids is not None and np.isfinite(tids[i]) and tids[i] >= 0:
            k = next((j for j, h in enumerate(held) if h[0] == int(tids[i])), k)
        oid, contour, pos = held[k]
        n = pos.shape[0]
        chain_rows.append(pd.DataFrame({"frame": np.full(n, fnum), "bead": np.arange(n),
                                        "x_um": pos[:, 0], "y_um": pos[:, 1]}))
        chains.append(pos)
        contours.append(contour)
        lab_rows.append({"frame": int(fnum), "t_s": float(t_s), "object_id": oid,
                         "contour_um": contour,
                         "true_extension_um": float(pos[:, 0].max() - pos[:, 0].min())})
    labels = pd.DataFrame(lab_rows, columns=["frame", "t_s", "object_id", "contour_um",
                                             "true_extension_um"])
    labels.insert(3, "label", [chain_labels([c], L)[0] for c, L in
                               zip(chains, contours, strict=True)] if chains else [])
    chain = (pd.concat(chain_rows, ignore_index=True) if chain_rows else
             pd.DataFrame(columns=["frame", "bead", "x_um", "y_um"]))
    return chain, labels


def write_truth(run_dir: Path, capture: ChainCapture, source_dir: Path | None = None) -> int:
    """Write truth_chain/truth_labels for every recorded molecule of ``run_dir`` (trajectories
    read from ``source_dir``, default ``run_dir``); returns the number of molecules."""
    src = source_dir or run_dir
    n = 0
    for folder in sorted((src / "molecules").glob("mol_*")):
        tp = folder / "trajectory.parquet"
        if not tp.exists():
            continue
        chain, labels = truth_tables(pd.read_parquet(tp), capture)
        dst = run_dir / "molecules" / folder.name
        chain.to_parquet(dst / TRUTH_CHAIN, index=False)
        labels.to_parquet(dst / TRUTH_LABELS, index=False)
        n += 1
    return n


def stretch_params(settings: Any, stretch_V: float = 50.0, search_V: float = 20.0) -> Any:
    """The protocol parameters ``ekstretch stretch`` uses by default for these settings."""
    from ekstretch.protocols.stretch import StretchParams, expected_intensity_adu

    s = settings
    contour = s.object.contour_length_um or 5.0
    return StretchParams(
        search_V=search_V, stretch_V=stretch_V, gain_V_per_um=s.control.gain_V_per_um,
        min_intensity=0.5 * expected_intensity_adu(s), min_extension_um=0.4 * contour,
        equilibrate_s=10.0, exclude_band_um=s.tracking.exclude_band_um or None,
        search_px=s.tracking.search_px, roi_px=s.tracking.roi_px,
        max_jump_um=s.tracking.jump_um,
    )


def _run_protocol(root: Path, settings: Any, calibration: Any, params: Any,
                  plan: dict[str, Any]) -> tuple[dict[str, Any], ChainCapture]:
    """One session of the stretch protocol into ``root``, exactly as ``ekstretch stretch``
    runs it (:func:`ekstretch.commands.dataset_run.run_session`), with the chains captured."""
    from ekstretch.commands.dataset_run import OpenRun, run_session
    from ekstretch.control.controllers import controller_params, make_controller
    from ekstretch.protocols.stretch import StretchProtocol

    s = settings
    ins, cap = _instrument_with_capture(s)
    ctrl = make_controller(s.control.controller, params.gain_V_per_um, params.search_V,
                           s.device.electronics.v_max_V,
                           **controller_params(s.control.controller, s, calibration))
    run = OpenRun(Path(root), s, calibration, ins, plan, "sim", None, 1, 0.0, [], 1, [])

    def machine(r: Any) -> Any:
        t = s.tracking
        return StretchProtocol(
            r.instrument.camera.sensor_shape, tuple(calibration.stagnation_px),
            r.instrument.camera.pixel_um, params, s.timing.frame_s,
            s.device.electronics.v_max_V, t.threshold_adu, t.neighborhood, t.min_density,
            r.next_molecule_id, r.t_offset_s)

    return run_session(run, "stretch", None, True, ctrl, machine), cap


def _plan(params: Any, duration_s: float) -> dict[str, Any]:
    return {"params": params.__dict__, "duration_s": float(duration_s),
            "search_V": params.search_V, "stretch_V": params.stretch_V,
            "gain_V_per_um": params.gain_V_per_um, "equilibrate_s": params.equilibrate_s,
            "generated_by": "ekstretch.conformations.twin"}


def generate_run(out: str | Path, preset: str, seed: int, duration_s: float,
                 stretch_V: float = 50.0, calibration: Any = None,
                 overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """A new twin stretch run in ``out`` (the dataset ``ekstretch stretch`` writes, with
    ``--calibration`` = ``calibration``; measured now when None) plus its truth files.
    ``overrides``: nested settings overrides (e.g. ``{"device": {"optics": {...}}}``).
    Returns the run's summary."""
    from ekstretch.config import load_settings
    from ekstretch.protocols.calibrate import calibrate_twin

    s = load_settings(preset, overrides={**(overrides or {}), "seed": int(seed)})
    cal = calibration if calibration is not None else calibrate_twin(s)
    p = stretch_params(s, stretch_V)
    Path(out).mkdir(parents=True, exist_ok=True)
    sm, cap = _run_protocol(Path(out), s, cal, p, _plan(p, duration_s))
    write_truth(Path(out), cap)
    return sm


def _run_kind(meta: dict[str, Any]) -> str | None:
    return meta.get("run_kind", meta.get("protocol"))


def replay_truth(run_dir: str | Path, check: bool = True) -> int:
    """Replay a twin stretch run to recover the true chains; writes the truth files into
    ``run_dir`` and returns the number of molecules. With ``check`` every replayed trajectory
    must equal the recorded one (x, extension, frame numbers)."""
    from ekstretch.config import Settings
    from ekstretch.protocols.stretch import StretchParams
    from ekstretch.tracking.calibration import Calibration

    run_dir = Path(run_dir)
    try:
        meta = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError) as exc:
        raise ReplayError(f"{run_dir}: no readable run.json ({exc})") from None
    if meta.get("backend", "sim") != "sim" or _run_kind(meta) != "stretch":
        raise ReplayError(f"{run_dir}: only twin stretch runs can be replayed "
                          f"(backend {meta.get('backend')!r}, run {_run_kind(meta)!r})")
    if int(meta.get("sessions", 1)) != 1:
        raise ReplayError(f"{run_dir}: a resumed run ({meta['sessions']} sessions) cannot be "
                          "replayed")
    if "plan" not in meta:
        raise ReplayError(f"{run_dir}: written by an older ekstretch (no plan in run.json); "
                          "it cannot be replayed by this version")
    s = Settings.model_validate(meta["settings"])
    cal = Calibration.from_dict(meta["calibration"])
    plan = dict(meta["plan"])
    p = StretchParams(**plan["params"])
    scratch = Path(tempfile.mkdtemp(prefix="ek_replay_"))
    try:
        _, cap = _run_protocol(scratch / "run", s, cal, p, plan)
        if check:
            _check_same(run_dir, scratch / "run")
        return write_truth(run_dir, cap, scratch / "run")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _check_same(recorded: Path, replayed: Path) -> None:
    for folder in sorted((recorded / "molecules").glob("mol_*")):
        a_p = folder / "trajectory.parquet"
        if not a_p.exists():
            continue
        b_p = replayed / "molecules" / folder.name / "trajectory.parquet"
        if not b_p.exists():
            raise ReplayError(f"replay of {recorded} has no {folder.name}")
        a, b = pd.read_parquet(a_p), pd.read_parquet(b_p)
        same = (len(a) == len(b) and np.array_equal(a["frame"], b["frame"])
                and np.allclose(a["x_um"], b["x_um"], equal_nan=True)
                and np.allclose(a["extension_um"], b["extension_um"], equal_nan=True))
        if not same:
            raise ReplayError(f"replay of {recorded} differs at {folder.name}: the run was not "
                              "made by this version of the twin (or not deterministically)")
