"""Fingerprint of the twin's output over five varied scenes: the SHA-256 of every image, truth
and frame timing. Run it before and after a change to the simulator; equal lines mean
bit-identical frames.

    PYTHONPATH=src python benchmarks/twin_fingerprint.py

Scenes: ``bead`` — two beads under P feedback, with a host late every 37 frames (drops);
``t4`` — T4 + bead + broken fragment, an exposure change, a long exposure and a removal;
``stretch`` — the stretch search scene (inflow, prefill, late host, a jump in time);
``mixture`` — a bead/T4 mixture flowing in; ``long_chain`` — 141-bead chains (NumPy truth path).
"""

from __future__ import annotations

import hashlib

import numpy as np

from ekstretch.config import load_settings
from ekstretch.physics.microscope import SimulatedMicroscope


def _hash_frame(h, fr) -> None:
    h.update(fr.image.tobytes())
    t = fr.truth
    for a in (t.object_id, t.broken, t.x_um, t.y_um, t.extension_um):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((list(t.kind), list(t.preset), t.v1_V, t.v2_V, fr.frame_number, fr.t_start_s,
                   fr.t_end_s, fr.t_available_s, fr.roi)).encode())


def _run(mic, n, vs, gain, h, late_every=0) -> None:
    fr = None
    for i in range(n):
        x = float(fr.truth.x_um[0]) if gain and fr is not None and fr.truth.x_um.size else 0.0
        mic.write_voltages(vs + gain * x, vs - gain * x)
        if late_every and i % late_every == late_every - 1:
            mic.clock.advance(2.5 * mic.frame_s)
        fr = mic.next_frame()
        _hash_frame(h, fr)
    h.update(repr((mic.dropped_frames, mic.frames_delivered, mic.world_t_s,
                   sorted(mic.objects))).encode())


def _centre_roi(mic, side: int) -> None:
    c, r = mic.stagnation_px
    mic.set_roi(int(c) - side // 2, int(r) - side // 2, side, side)


def fingerprints() -> dict[str, str]:
    """Scene name → SHA-256 hex digest of its frames."""
    out = {}
    h = hashlib.sha256()
    s = load_settings("bead190", overrides={"timing": {"frame_s": 0.01, "exposure_s": 0.01},
                                            "seed": 1})
    mic = SimulatedMicroscope(s, inflow=False)
    _centre_roi(mic, 128)
    mic.add_object(0.0, 0.0)
    mic.add_object(3.0, -2.0)
    _run(mic, 150, 20.0, 1.1, h, late_every=37)
    out["bead"] = h.hexdigest()

    h = hashlib.sha256()
    s = load_settings("t4", overrides={"seed": 2})
    mic = SimulatedMicroscope(s, inflow=False)
    _centre_roi(mic, s.tracking.roi_px)
    mic.add_object(0.0, 0.0)
    mic.add_object(5.0, 5.0, preset="bead190")
    mic.add_object(-4.0, 2.0, broken=True, fraction=0.5)
    _run(mic, 40, 20.0, 2.2, h)
    mic.set_exposure(0.02, 0.05)
    _run(mic, 20, 30.0, 2.2, h)
    h.update(mic.long_exposure(0.3, 10.0, 12.0).tobytes())
    mic.remove_object(0)
    _run(mic, 10, 20.0, 0.0, h)
    out["t4"] = h.hexdigest()

    h = hashlib.sha256()
    s = load_settings("t4", overrides={"sample": {"concentration_pM": 0.1}, "seed": 3})
    mic = SimulatedMicroscope(s, inflow=True, prefill=True)
    _run(mic, 80, 50.0, 0.0, h, late_every=23)
    mic.advance_to(mic.clock.now() + 3.0)
    _run(mic, 20, 50.0, 0.0, h)
    out["stretch"] = h.hexdigest()

    h = hashlib.sha256()
    mix = {"concentration_pM": 0.1, "mixture": {"t4": 0.5, "bead190": 0.5}}
    s = load_settings("t4", overrides={"sample": mix, "seed": 4})
    mic = SimulatedMicroscope(s, inflow=True, prefill=True)
    _run(mic, 60, 40.0, 0.0, h)
    out["mixture"] = h.hexdigest()

    h = hashlib.sha256()
    s = load_settings("t4", overrides={"object": {"n_springs": 140}, "seed": 5})
    mic = SimulatedMicroscope(s, inflow=False)
    mic.add_object(0.0, 0.0)
    mic.add_object(10.0, 0.0)
    _run(mic, 8, 20.0, 0.0, h)
    out["long_chain"] = h.hexdigest()
    return out


if __name__ == "__main__":
    for name, digest in fingerprints().items():
        print(name, digest[:16])
