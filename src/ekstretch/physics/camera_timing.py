"""When the twin's camera exposes and delivers frames: ROI, exposure, frame period, sequence.

Frame n (0-based) of a sequence started at t0 exposes over
``[t0 + n·frame_s, t0 + n·frame_s + exposure_s]`` and reaches the host at
``t_end + readout(rows) + transfer(pixels)`` (:meth:`CameraTiming.latency_s`). A host that
asks late gets the newest frame already available; the frames it did not pick up are
dropped (counted), as with a camera's newest-frame polling. Frame numbers keep counting
across sequences, like a camera's image counter.

Pure bookkeeping on times handed in (no clock, no randomness): the microscope façade asks
:meth:`CameraTiming.next_exposure` which frame to expose and reports back with
:meth:`CameraTiming.delivered`.
"""

from __future__ import annotations

import math

from ekstretch.config import CameraConfig

__all__ = ["CameraTiming", "centred_roi"]


def centred_roi(sensor_shape: tuple[int, int], size: int) -> tuple[int, int, int, int]:
    """A square ROI of side ``size`` px centred on a sensor of (height, width) px:
    (x0, y0, width, height)."""
    h, w = sensor_shape
    return ((w - size) // 2, (h - size) // 2, size, size)


class CameraTiming:
    """ROI, exposure and frame period of the twin's camera, and its frame sequence.

    Args:
        camera: the camera configuration (sensor size, line time, transfer rate).
        exposure_s, frame_s: exposure and frame period, s (0 < exposure ≤ frame).
        roi: (x0, y0, width, height), sensor px.
    """

    def __init__(self, camera: CameraConfig, exposure_s: float, frame_s: float,
                 roi: tuple[int, int, int, int]) -> None:
        self.camera = camera
        self.exposure_s = float(exposure_s)
        self.frame_s = float(frame_s)
        x0, y0, width, height = roi
        self.roi: tuple[int, int, int, int] = (int(x0), int(y0), int(width), int(height))
        self.t0_s: float | None = None  # start of the running sequence (None: stopped)
        self.next_n = 0  # next frame of the sequence to expose
        self.frame_base = 0  # frames of earlier sequences (the image counter's offset)
        self.frames_delivered = 0
        self.dropped_frames = 0
        self._latency: tuple[tuple[int, ...] | None, float] = (None, 0.0)

    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width) of the sensor, px."""
        return self.camera.sensor_height_px, self.camera.sensor_width_px

    @property
    def readout_s(self) -> float:
        """Rolling readout time of the current ROI, s."""
        return self.camera.readout_s(self.roi[3])

    @property
    def transfer_s(self) -> float:
        """Host transfer time of one frame of the current ROI, s."""
        return self.camera.transfer_s(self.roi[2] * self.roi[3])

    @property
    def running(self) -> bool:
        """Whether a sequence is running."""
        return self.t0_s is not None

    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the ROI in sensor px (stops a running sequence); raises ValueError for an ROI
        off the sensor or one whose readout exceeds the frame period."""
        h, w = self.sensor_shape
        if width <= 0 or height <= 0 or x0 < 0 or y0 < 0 or x0 + width > w or y0 + height > h:
            raise ValueError(
                f"ROI (x0={x0}, y0={y0}, w={width}, h={height}) must lie inside the "
                f"{w}×{h} sensor"
            )
        readout = self.camera.readout_s(int(height))
        if readout > self.frame_s + 1e-12:
            raise ValueError(
                f"an ROI of {height} rows reads out in {readout * 1e3:.2f} ms, longer than the "
                f"{self.frame_s * 1e3:.2f} ms frame; use fewer rows or a longer frame"
            )
        self.roi = (int(x0), int(y0), int(width), int(height))
        self.t0_s = None

    def set_exposure(self, exposure_s: float, frame_s: float | None = None) -> None:
        """Set exposure (and optionally frame period), s; exposure ≤ frame, and the frame
        no shorter than the ROI's readout (stops a running sequence)."""
        frame_s = self.frame_s if frame_s is None else frame_s
        if not (0 < exposure_s <= frame_s):
            raise ValueError(f"need 0 < exposure_s ({exposure_s}) <= frame_s ({frame_s})")
        if frame_s < self.readout_s:
            raise ValueError(
                f"frame_s={frame_s} is shorter than the {self.roi[3]}-row ROI's readout "
                f"{self.readout_s:.4g} s; use a smaller ROI or a longer frame"
            )
        self.exposure_s, self.frame_s = float(exposure_s), float(frame_s)
        self.t0_s = None

    def start(self, t0_s: float) -> None:
        """Start a sequence whose first frame begins exposing at t0_s."""
        self.frame_base += self.next_n
        self.t0_s = t0_s
        self.next_n = 0

    def stop(self) -> None:
        """Stop the sequence."""
        self.t0_s = None

    def next_exposure(self, now_s: float, world_t_s: float) -> tuple[int, float, float]:
        """The frame to expose next for a host asking at ``now_s`` with the world at
        ``world_t_s``: (n, t_start, t_end).

        The newest frame already available at now_s, or the next one to come; frames
        superseded meanwhile count as dropped. An exposure that would begin before world
        time (a host later than a whole frame) is skipped for the first one that does not.
        """
        if self.t0_s is None:
            raise RuntimeError("no sequence running: call start() first")
        t0 = self.t0_s
        lat = self.latency_s
        n = self.next_n
        n_avail = math.floor((now_s - lat - self.exposure_s - t0) / self.frame_s + 1e-9)
        if n_avail > n:
            self.dropped_frames += n_avail - n
            n = n_avail
        t_start = t0 + n * self.frame_s
        t_end = t_start + self.exposure_s
        if t_start < world_t_s - 1e-12:
            n = math.ceil((world_t_s - t0) / self.frame_s - 1e-9)
            t_start = t0 + n * self.frame_s
            t_end = t_start + self.exposure_s
        return n, t_start, t_end

    def delivered(self, n: int, t_end_s: float) -> tuple[int, float]:
        """Frame n of the sequence was exposed until t_end_s: (its frame number, the time
        it reaches the host)."""
        self.next_n = n + 1
        self.frames_delivered += 1
        return self.frame_base + n, t_end_s + self.latency_s

    @property
    def latency_s(self) -> float:
        """End of exposure → frame at the host: readout + transfer of the ROI, s."""
        if self._latency[0] != self.roi:
            self._latency = (self.roi, self.readout_s + self.transfer_s)
        return self._latency[1]
