"""The frame-synchronised feedback loop, with a watchdog and safe shutdown.

Each iteration: wait for the next frame → track it → ask the policy (the protocol's state
machine) for voltages → write them → record one row. Two timing modes:

``asap`` (default)
    voltages are written as soon as the frame is tracked: latency = the camera's readout and
    transfer + processing.
``frame``
    the paper's timing: voltages computed from frame n are written one frame period after the
    end of frame n's exposure — exactly one frame of latency.

Processing longer than a frame in ``max_overruns`` consecutive frames stops the loop on a
wall clock (the corrections would come late); on a virtual clock (the twin waits for the host)
overruns are only counted in ``LoopResult.overruns``.

On every exit — normal end, exception, Ctrl-C, SIGTERM, camera timeout, processing overrun,
a voltage request beyond the limits — the outputs go to 0 V and the records so far are kept in
the result, with ``stop_reason`` saying why.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ekstretch.clock import Clock, VirtualClock
from ekstretch.hardware.base import Camera, CameraTimeout, Frame, VoltageLimitError, VoltageOutput

RECORD_COLUMNS = (
    "t_s", "frame", "x_um", "y_um", "extension_um", "intensity", "V1", "V2", "phase",
    "processing_us", "true_id", "true_x_um", "true_y_um", "true_extension_um",
)
"""Per-frame record columns. The ``true_*`` columns hold the simulator's ground truth of the
object nearest to the measurement (NaN / −1 on real hardware)."""


@dataclass(frozen=True)
class Observation:
    """The tracker's answer for one frame (µm relative to the stagnation point, ADU)."""

    found: bool
    x_um: float = float("nan")
    y_um: float = float("nan")
    extension_um: float = float("nan")
    intensity: float = float("nan")
    status: str = "ok"
    extra: Any = None


@dataclass(frozen=True)
class Command:
    """The policy's answer: voltages to write (V) and the phase label to record.

    ``stop`` ends the loop after this frame (``reason`` goes into stop_reason).
    """

    v1: float
    v2: float
    phase: str
    stop: bool = False
    reason: str = ""


Policy = Callable[[Frame, Observation], Command]
Tracker = Callable[[Frame], Observation]


class Terminated(BaseException):
    """SIGTERM received during the loop."""


class Recorder:
    """Columnar per-frame records, growing in chunks (cheap appends on the hot path)."""

    def __init__(self, capacity: int = 4096) -> None:
        self._n = 0
        self._num = {c: np.empty(capacity) for c in RECORD_COLUMNS if c != "phase"}
        self._phase: list[str] = []

    def __len__(self) -> int:
        return self._n

    def append(self, **row: Any) -> None:
        """Add one frame's row (all RECORD_COLUMNS)."""
        if self._n == len(self._num["t_s"]):
            for k, v in self._num.items():
                self._num[k] = np.concatenate([v, np.empty_like(v)])
        for k, arr in self._num.items():
            arr[self._n] = row[k]
        self._phase.append(row["phase"])
        self._n += 1

    def columns(self) -> dict[str, np.ndarray]:
        """The records as arrays (copies), frame as int64."""
        out = {k: v[: self._n].copy() for k, v in self._num.items()}
        out["frame"] = out["frame"].astype(np.int64)
        out["true_id"] = out["true_id"].astype(np.int64)
        out["phase"] = np.array(self._phase, dtype=object)
        return {k: out[k] for k in RECORD_COLUMNS}

    def to_dataframe(self):
        """The records as a pandas DataFrame with RECORD_COLUMNS."""
        import pandas as pd

        return pd.DataFrame(self.columns())


@dataclass
class LoopResult:
    """What a run of the loop leaves behind."""

    records: Recorder
    stop_reason: str
    error: str | None = None
    frames: int = 0
    dropped_frames: int = 0
    overruns: int = 0
    overhead_us: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class LoopSettings:
    """Timing of the loop (s)."""

    frame_s: float
    timing: Literal["asap", "frame"] = "asap"
    processing_s: float = 5e-5
    watchdog_frames: float = 5.0
    max_overruns: int = 3

    def __post_init__(self) -> None:
        if self.timing not in ("asap", "frame"):
            raise ValueError(f"timing must be 'asap' or 'frame', got {self.timing!r}")
        if not self.frame_s > 0:
            raise ValueError(f"frame_s must be > 0, got {self.frame_s}")


class FrameLoop:
    """Runs camera → tracker → policy → output, frame by frame.

    Args:
        camera, output: hardware (or twin) interfaces.
        clock: the loop's clock (a VirtualClock shared with the twin, or a WallClock).
        settings: timing mode and watchdog.
        tracker: frame → Observation.
        on_frame: optional observer called with (frame, observation, command) after each
            write (dataset writers, dashboards); it must be fast and must not raise.
    """

    def __init__(
        self,
        camera: Camera,
        output: VoltageOutput,
        clock: Clock,
        settings: LoopSettings,
        tracker: Tracker,
        on_frame: Callable[[Frame, Observation, Command], None] | None = None,
    ) -> None:
        self.camera = camera
        self.output = output
        self.clock = clock
        self.settings = settings
        self.tracker = tracker
        self.on_frame = on_frame
        self.virtual = isinstance(clock, VirtualClock)
        self._stop_requested: str | None = None

    def request_stop(self, reason: str = "stopped by user") -> None:
        """Ask the loop to end after the current frame (thread-safe)."""
        self._stop_requested = reason

    def run(
        self,
        policy: Policy,
        max_frames: int | None = None,
        until_s: float | None = None,
        recorder: Recorder | None = None,
    ) -> LoopResult:
        """Run until the policy stops, max_frames, until_s (clock time) or a fault."""
        rec = recorder or Recorder()
        st = self.settings
        result = LoopResult(rec, "completed")
        old_handler = None
        main_thread = threading.current_thread() is threading.main_thread()
        if main_thread:
            old_handler = signal.getsignal(signal.SIGTERM)
            signal.signal(signal.SIGTERM, _raise_terminated)
        overruns = 0
        n = 0
        timeout = st.watchdog_frames * st.frame_s
        try:
            self.camera.start_sequence()
            while True:
                if max_frames is not None and n >= max_frames:
                    result.stop_reason = "completed"
                    break
                if until_s is not None and self.clock.now() >= until_s:
                    result.stop_reason = "duration"
                    break
                if self._stop_requested:
                    result.stop_reason = self._stop_requested
                    break
                frame = self.camera.next_frame(timeout)
                w0 = time.perf_counter()
                obs = self.tracker(frame)
                cmd = policy(frame, obs)
                w1 = time.perf_counter()
                proc_s = w1 - w0
                if proc_s > st.frame_s:
                    overruns += 1
                    result.overruns += 1
                    # on a virtual clock the twin waits for the host: an overrun there is a
                    # busy machine, not a late correction, so it is counted but not fatal
                    if not self.virtual and overruns >= st.max_overruns:
                        result.stop_reason = "processing_overrun"
                        result.error = (
                            f"processing took {proc_s * 1e3:.1f} ms > frame "
                            f"{st.frame_s * 1e3:.1f} ms in {overruns} consecutive frames"
                        )
                        break
                else:
                    overruns = 0
                if self.virtual:
                    self.clock.sleep_until(max(self.clock.now(), frame.t_available_s))
                    self.clock.advance(st.processing_s)  # type: ignore[attr-defined]
                if st.timing == "frame":
                    self.clock.sleep_until(frame.t_exposure_end_s + st.frame_s)
                self.output.write(cmd.v1, cmd.v2)
                tid, tx, ty, te = _nearest_truth(frame.truth, obs)
                rec.append(
                    t_s=frame.t_exposure_end_s, frame=frame.frame_number, x_um=obs.x_um,
                    y_um=obs.y_um, extension_um=obs.extension_um, intensity=obs.intensity,
                    V1=cmd.v1, V2=cmd.v2, phase=cmd.phase, processing_us=proc_s * 1e6,
                    true_id=tid, true_x_um=tx, true_y_um=ty, true_extension_um=te,
                )
                if self.on_frame is not None:
                    self.on_frame(frame, obs, cmd)
                result.overhead_us.append((time.perf_counter() - w1) * 1e6)
                n += 1
                if cmd.stop:
                    result.stop_reason = cmd.reason or "completed"
                    break
        except CameraTimeout as exc:
            result.stop_reason = "camera_timeout"
            result.error = str(exc)
        except VoltageLimitError as exc:
            result.stop_reason = "voltage_limit"
            result.error = str(exc)
        except KeyboardInterrupt:
            result.stop_reason = "interrupted"
            result.error = "interrupted by Ctrl-C"
        except Terminated:
            result.stop_reason = "terminated"
            result.error = "terminated by SIGTERM"
        except Exception as exc:  # noqa: BLE001 - any fault must end safely, and be reported
            result.stop_reason = "error"
            result.error = f"{type(exc).__name__}: {exc}"
        finally:
            _safe_zero(self.output)
            try:
                self.camera.stop_sequence()
            except Exception:  # noqa: BLE001 - already shutting down
                pass
            if main_thread and old_handler is not None:
                signal.signal(signal.SIGTERM, old_handler)
        result.frames = n
        result.dropped_frames = int(getattr(self.camera, "dropped_frames", 0))
        return result


def _nearest_truth(truth: Any, obs: Observation) -> tuple[int, float, float, float]:
    """Ground truth of the simulated object nearest to the measurement (twin only)."""
    if truth is None or not obs.found or len(truth.object_id) == 0:
        return -1, np.nan, np.nan, np.nan
    d2 = (truth.x_um - obs.x_um) ** 2 + (truth.y_um - obs.y_um) ** 2
    k = int(np.argmin(d2))
    return (int(truth.object_id[k]), float(truth.x_um[k]), float(truth.y_um[k]),
            float(truth.extension_um[k]))


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated()


def _safe_zero(output: VoltageOutput) -> None:
    """Zero the outputs, retrying once; never raises."""
    for _ in range(2):
        try:
            output.zero()
            return
        except Exception:  # noqa: BLE001 - keep trying to reach a safe state
            continue
