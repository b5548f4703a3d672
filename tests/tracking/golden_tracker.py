"""Seeded twin frames and the default tracker's outputs on them, for the equality test.

``tracker_golden.json`` holds the outputs of the tracker as it was before its kernels were
made faster (commit f963bab: eager 3×3 smoothing and residual image of the whole ROI); the
test (``test_tracking_golden.py``) recomputes them with the current code on the same frames
and requires them equal bit for bit. Regenerate only on purpose (a deliberate change of the
tracker's results)::

    PYTHONPATH=src python -m tests.tracking.golden_tracker --write

Scenes (the twin's real render path, :class:`~ekstretch.physics.microscope.SimulatedMicroscope`):
a T4 DNA stretched in a 448-px ROI under truth feedback; four λ coils drifting into it (merged
and recovered frames: the float32 re-clustering); a bead in a 128-px ROI; every frame also
through ``track_frame_local`` with the non-default branches (raw image, fixed threshold,
given background, a box at the frame edge, no box).
"""

from __future__ import annotations

import json
import math
import struct
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope
from ekstretch.tracking.measure import Measurement, track_frame_local
from ekstretch.tracking.roi import RoiTracker

GOLDEN = Path(__file__).with_name("tracker_golden.json")


def _dna_frames() -> Iterator[tuple[str, np.ndarray, tuple[int, int], tuple[float, float], float]]:
    s = load_settings("t4", overrides={"seed": 11, "tracking": {"search_px": 448}})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    sx, sy = mic.stagnation_px
    for i in range(40):
        fr = mic.next_frame()
        x, y = float(fr.truth.x_um[0]), float(fr.truth.y_um[0])
        v = 0.0 if i < 6 else 60.0
        mic.write_voltages(v + 2.0 * x, max(v - 2.0 * x, 0.0))
        if i == 24:  # four λ coils 3 µm off the molecule: merged and recovered frames follow
            for j in range(4):
                mic.add_object(x - 3.0 + 2.0 * j, y + 3.0, preset="lambda")
        yield "dna", fr.image, fr.roi[:2], (sx - 0.5, sy - 0.5), mic.pixel_um


def _bead_frames() -> Iterator[tuple[str, np.ndarray, tuple[int, int], tuple[float, float], float]]:
    s = load_settings("bead190", overrides={"seed": 12, "tracking": {"search_px": 128}})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    sx, sy = mic.stagnation_px
    for _ in range(30):
        fr = mic.next_frame()
        mic.write_voltages(0.0, 0.0)
        yield "bead", fr.image, fr.roi[:2], (sx - 0.5, sy - 0.5), mic.pixel_um


def _bits(v: float) -> str:
    """A float's exact value (hex of its IEEE-754 bits; NaN payloads aside)."""
    v = float(v)
    return "nan" if math.isnan(v) else struct.pack(">d", v).hex()


def _measurement(m: Measurement) -> list:
    return [m.found, m.n_pixels, list(m.bbox), m.touches_edge,
            *(_bits(getattr(m, f)) for f in (
                "x_um", "y_um", "x_px", "y_px", "extension_x_um", "extension_y_um", "intensity",
                "angle_rad", "length_major_um", "length_minor_um", "sigma_major_um",
                "sigma_minor_um", "background", "threshold", "extent_x_um", "noise_sigma"))]


def outputs() -> dict[str, list]:
    """Every scene's tracker outputs (see the module docstring)."""
    out: dict[str, list] = {}
    for scene, frames in (("dna", _dna_frames), ("bead", _bead_frames)):
        tracker: RoiTracker | None = None
        rows = []
        for _, image, origin, st, pixel_um in frames():
            if tracker is None:
                tracker = RoiTracker(st, pixel_um, max_jump_um=None)
            r = tracker.update(image, origin)
            rows.append([r.status.value, int(r.flags), _bits(r.intensity_ratio),
                         _bits(r.n_pixels_ratio), _measurement(r.measurement)])
            x0, y0 = origin
            loc = (st[0] - x0, st[1] - y0)
            ny, nx = image.shape
            for kw in ({"prefilter": False}, {"threshold": float(np.median(image)) + 40.0},
                       {"background": float(np.median(image))},
                       {"box": (nx - 6, ny // 2, 6, 5)}, {"box": (nx // 2 - 20, ny // 2 - 4,
                                                                 40, 9)},
                       {"prefilter": False, "box": (nx // 2 - 20, ny // 2 - 4, 40, 9)},
                       {"threshold": float(np.median(image)) + 20.0, "prefilter": True}):
                m = track_frame_local(image, loc, pixel_um, **kw)  # type: ignore[arg-type]
                rows.append(_measurement(m))
            f32 = image.astype(np.float32)
            f32[: ny // 3, : nx // 3] = np.nan
            rows.append(_measurement(track_frame_local(f32, loc, pixel_um)))
        out[scene] = rows
    return out


if __name__ == "__main__":
    if "--write" in sys.argv:
        GOLDEN.write_text(json.dumps(outputs()))
        print(f"wrote {GOLDEN}")
    else:
        print(json.dumps(outputs())[:400])
