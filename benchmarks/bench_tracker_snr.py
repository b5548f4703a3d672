"""Detection vs false detections of the tracker on the twin's bead frames across SNR 3–20.

Run ``python benchmarks/bench_tracker_snr.py [--frames-per-snr 500] [--seed 0] [--json]
[--no-trackpy]``. Numbers are reported in docs/tracking.md ("Detection vs SNR").

Frames: :class:`tests.tracking.synthetic.TwinBeadCamera` — the twin's PSF (bead190 preset:
σ = 0.30 µm = 1.64 px at 0.183 µm/px) and sCMOS model (shot, read and dark noise, the
sensor's hot pixels, 16-bit ADC), 128 × 128 px ROI. SNR = expected peak pixel signal above
background / background noise sigma (both ADU). Two backgrounds: the preset's (0.5 photons/px
in the 5-ms exposure: read-noise limited, σ = 1.42 ADU) and a bright one (40 photons/px,
shot-noise limited, σ = 5.1 ADU).

Sequences of 50 frames: the bead moves as an Ornstein–Uhlenbeck walk about the ROI centre
(0.7 px rms step per axis); in every 10th frame it is absent ("blank"). Each tracker starts
at the bead's first position (as after a search) and runs through the sequence:

* ``found``: object frames where the tracker reports the object (status ``ok``) within 2 px
  of the truth (fraction of object frames);
* ``off``: object frames where it reports something ≥ 2 px from the truth;
* ``blank``: blank frames where it reports something (with the history of the sequence);
* ``fresh``: blank frames given to a new tracker (no history: ROI-border background).

"False detections" = off + blank, as a fraction of all frames of the sequences.

Trackers: ``RoiTracker`` with its defaults (smoothed detection image, local threshold
k = ``DEFAULT_DETECT_K_SIGMA``), the same with other k, the raw binary image with a local
k = 3 threshold, the previous default (raw image, whole-frame k = 5 threshold), and
``trackpy.locate`` (diameter 9 px, ``minmass`` set per background to the 99th percentile of
the brightest feature on 300 separate blank frames, i.e. calibrated to ≈ 1 % false positives;
the feature nearest the previous position is taken).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "tracking"))

from synthetic import TwinBeadCamera  # noqa: E402

from ekstretch.tracking.measure import track_frame  # noqa: E402
from ekstretch.tracking.roi import RoiTracker, TrackStatus  # noqa: E402
from ekstretch.tracking.threshold import DEFAULT_DETECT_K_SIGMA, auto_threshold  # noqa: E402

SNRS = (3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0)
SEQ_LEN = 50
BLANK_EVERY = 10
STEP_PX = 0.7
MATCH_PX = 2.0
SHAPE = (128, 128)
CENTRE = ((SHAPE[1] - 1) / 2.0, (SHAPE[0] - 1) / 2.0)


class _Old:
    """The previous default: raw binary image, whole-frame median + 5·MAD threshold."""

    def __init__(self, pixel_um: float) -> None:
        self.pixel_um = pixel_um
        self.start = CENTRE

    def reset(self, xy):
        self.start = xy

    def update(self, frame):
        m = track_frame(frame, CENTRE, self.pixel_um, auto_threshold(frame, 5.0),
                        start_px=self.start)
        if m.found:
            self.start = (m.x_px, m.y_px)
            return (m.x_px, m.y_px)
        return None


class _Roi:
    def __init__(self, pixel_um: float, **kw) -> None:
        self.t = RoiTracker(CENTRE, pixel_um, **kw)
        self.pixel_um = pixel_um
        self.flags = 0

    def reset(self, xy):
        self.t.reset(((xy[0] - CENTRE[0]) * self.pixel_um, (xy[1] - CENTRE[1]) * self.pixel_um))

    def update(self, frame):
        r = self.t.update(frame, (0, 0))
        self.flags += bool(r.flags)
        if r.status is TrackStatus.OK:
            return (r.measurement.x_px, r.measurement.y_px)
        return None


class _Trackpy:
    def __init__(self, minmass: float) -> None:
        self.minmass = minmass
        self.start = CENTRE

    def reset(self, xy):
        self.start = xy

    def update(self, frame):
        f = _locate(frame, self.minmass)
        if len(f) == 0:
            return None
        d = np.hypot(f["x"].to_numpy() - self.start[0], f["y"].to_numpy() - self.start[1])
        k = int(np.argmin(d))
        xy = (float(f["x"].iloc[k]), float(f["y"].iloc[k]))
        self.start = xy
        return xy


def _locate(frame, minmass):
    import trackpy

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return trackpy.locate(frame, 9, minmass=minmass, preprocess=True)


def _trackers(cam: TwinBeadCamera, minmass: float | None) -> dict:
    out = {
        "default": lambda: _Roi(cam.pixel_um),
        **{f"smooth k={k:g}": (lambda k=k: _Roi(cam.pixel_um, k_sigma=k))
           for k in (2.5, 3.0, 3.5, 4.0, 5.0) if k != DEFAULT_DETECT_K_SIGMA},
        "raw local k=3": lambda: _Roi(cam.pixel_um, prefilter=False, k_sigma=3.0),
        "old raw global k=5": lambda: _Old(cam.pixel_um),
    }
    if minmass is not None:
        out["trackpy"] = lambda: _Trackpy(minmass)
    return out


def _sequence(cam, rng, snr, n_frames):
    """(frames, truths); truth None for a blank frame."""
    frames, truth = [], []
    x, y = CENTRE[0] + rng.uniform(-0.5, 0.5), CENTRE[1] + rng.uniform(-0.5, 0.5)
    for i in range(n_frames):
        x += -0.1 * (x - CENTRE[0]) + rng.normal(0.0, STEP_PX)
        y += -0.1 * (y - CENTRE[1]) + rng.normal(0.0, STEP_PX)
        if i % BLANK_EVERY == BLANK_EVERY // 2:
            frames.append(cam.frame(rng))
            truth.append(None)
        else:
            frames.append(cam.frame(rng, x, y, snr))
            truth.append((x, y))
    return frames, truth


def run(frames_per_snr: int = 500, seed: int = 0, use_trackpy: bool = True,
        snrs=SNRS, n_fresh: int = 200) -> dict:
    """Detection table: {background: {tracker: {snr: {found, off, blank, fresh}}}}."""
    backgrounds = {"preset (0.5 ph/px)": None, "bright (40 ph/px)": 40.0}
    result: dict = {"frames_per_snr": frames_per_snr, "seed": seed, "match_px": MATCH_PX,
                    "default_k_sigma": DEFAULT_DETECT_K_SIGMA, "tables": {}, "noise_adu": {}}
    n_seq = max(1, frames_per_snr // SEQ_LEN)
    for b_i, (bname, bg) in enumerate(backgrounds.items()):
        cam = TwinBeadCamera(background_photons=bg, shape=SHAPE)
        result["noise_adu"][bname] = cam.noise_adu
        rng = np.random.default_rng([seed, b_i])
        fresh_frames = [cam.frame(rng) for _ in range(n_fresh)]
        minmass = None
        if use_trackpy:
            calib = [cam.frame(rng) for _ in range(300)]
            peaks = []
            for f in calib:
                feats = _locate(f, 0.0)
                peaks.append(float(feats["mass"].max()) if len(feats) else 0.0)
            minmass = float(np.percentile(peaks, 99))
            result.setdefault("trackpy_minmass", {})[bname] = minmass
        makers = _trackers(cam, minmass)
        table: dict = {name: {} for name in makers}
        for snr in snrs:
            seqs = [_sequence(cam, rng, snr, SEQ_LEN) for _ in range(n_seq)]
            for name, make in makers.items():
                found = off = blank = n_obj = n_blank = flagged = 0
                for frames, truth in seqs:
                    t = make()
                    t.reset(truth[0])
                    for f, tr in zip(frames, truth, strict=True):
                        xy = t.update(f)
                        if tr is None:
                            n_blank += 1
                            blank += xy is not None
                            continue
                        n_obj += 1
                        if xy is None:
                            continue
                        if math.hypot(xy[0] - tr[0], xy[1] - tr[1]) < MATCH_PX:
                            found += 1
                        else:
                            off += 1
                    flagged += getattr(t, "flags", 0)
                fresh = 0
                for f in fresh_frames[: max(20, n_fresh // len(snrs))]:
                    t = make()
                    fresh += t.update(f) is not None
                n_fr = min(len(fresh_frames), max(20, n_fresh // len(snrs)))
                table[name][snr] = {
                    "found": found / n_obj, "off": off / n_obj, "blank": blank / n_blank,
                    "fresh": fresh / n_fr,
                    "false": (off + blank) / (n_obj + n_blank),
                    "flagged": flagged / (n_obj + n_blank),
                }
        result["tables"][bname] = table
    return result


def format_table(r: dict) -> str:
    lines = []
    for bname, table in r["tables"].items():
        lines.append(f"background {bname}, noise sigma {r['noise_adu'][bname]:.2f} ADU: "
                     "found % / false % (off+blank) per SNR")
        snrs = list(next(iter(table.values())).keys())
        lines.append(f"{'tracker':<20}" + "".join(f"{'SNR ' + format(s, 'g'):>13}" for s in snrs)
                     + f"{'fresh blank':>13}")
        for name, row in table.items():
            cells = "".join(f"{100 * row[s]['found']:>7.1f}/{100 * row[s]['false']:<5.1f}"
                            for s in snrs)
            fresh = np.mean([row[s]["fresh"] for s in snrs])
            lines.append(f"{name:<20}{cells}{100 * fresh:>12.1f}%")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames-per-snr", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-trackpy", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    r = run(a.frames_per_snr, a.seed, not a.no_trackpy)
    if a.json:
        print(json.dumps(r, indent=1, default=str))
    else:
        print(format_table(r))


if __name__ == "__main__":
    main()
