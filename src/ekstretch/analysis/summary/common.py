"""What every run kind's summary.json has, and the helpers the per-kind modules share.

Common keys (every kind): ``run_kind``, ``object``, ``seed``, ``backend``, ``software_version``,
``stop_reason``, ``error``, ``frames``, ``dropped_frames``, ``overruns``, ``camera_rearms``,
``paused_s``, ``control_path_median_ms``, ``control_path_p999_ms``, ``control_path_max_ms``,
``wall_s``, ``sessions``, ``controller``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from ekstretch.data.reader import RunData

FloatArray = npt.NDArray[np.float64]


def json_float(v: Any) -> float | None:
    """JSON-friendly float: None for NaN/inf and for what is not a number."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def common_fields(run: RunData) -> dict[str, Any]:
    """The keys every run kind's summary has."""
    m = run.meta
    s = run.settings
    stops = run.of_kind("stop")
    out: dict[str, Any] = {
        "run_kind": run.run_kind,
        "object": (s.get("object") or {}).get("name"),
        "seed": m.get("seed"),
        "backend": m.get("backend"),
        "hardware_profile": m.get("hardware_profile"),
        "software_version": m.get("software_version"),
        "sessions": int(m.get("sessions", 1)),
        "frame_time_s": (s.get("timing") or {}).get("frame_s"),
        "exposure_s": (s.get("timing") or {}).get("exposure_s"),
        "controller": (m.get("plan") or {}).get("controller",
                                                (s.get("control") or {}).get("controller")),
    }
    if stops:
        last = stops[-1]
        out.update(
            stop_reason=last.get("stop_reason"), error=last.get("error"),
            frames=int(sum(d.get("frames", 0) for d in stops)),
            dropped_frames=int(sum(d.get("dropped_frames", 0) for d in stops)),
            overruns=int(sum(d.get("overruns", 0) for d in stops)),
            camera_rearms=int(sum(d.get("rearms", 0) for d in stops)),
            paused_s=float(sum(d.get("paused_s", 0.0) for d in stops)),
            wall_s=float(sum(d.get("wall_s", 0.0) for d in stops)),
        )
    else:
        out.update(stop_reason="killed", error="the run has no stop record (killed?)",
                   frames=int(len(run.frames)))
    if "track_flags" in run.frames:
        fl = run.frames["track_flags"].astype(str)
        st = run.frames["track_status"].astype(str)
        out.update(frames_merged=int(fl.str.contains("merged").sum()),
                   frames_jumped=int(fl.str.contains("jumped").sum()),
                   frames_recovered=int(fl.str.contains("recovered").sum()),
                   frames_lost_merged=int((st == "lost_merged").sum()))
    ctl = run.of_kind("control")
    out.update(controls=len(ctl), controls_refused=sum(1 for d in ctl if not d.get("accepted")))
    cp = run.frames["control_path_us"].to_numpy(float) if "control_path_us" in run.frames \
        else np.zeros(0)
    out.update(control_path_median_ms=json_float(np.median(cp) / 1e3) if cp.size else None,
               control_path_p999_ms=json_float(np.percentile(cp, 99.9) / 1e3) if cp.size else None,
               control_path_max_ms=json_float(cp.max() / 1e3) if cp.size else None)
    return out


def experiment_time_s(run: RunData) -> float:
    """Experiment time covered by the run's sessions, s."""
    t = 0.0
    for d in run.events:
        t = max(t, float(d.get("t_s") or 0.0))
    return t
