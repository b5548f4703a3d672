"""The digital twin: a simulated microscope that owns the world and its clock.

``SimulatedMicroscope`` advances beads and DNA chains in the cross-slot field under the
voltages written to it, renders what the camera sees, and returns frames with their timing
and the ground truth. Time is virtual (:class:`~ekstretch.clock.VirtualClock`); a voltage acts
from the moment it is written on that clock, so the feedback latency comes out of the frame
timing (exposure, readout, transfer, processing), not from a hard-coded delay.

It is a façade over four parts, each usable and testable on its own:

* :mod:`~ekstretch.physics.world` — the objects and their Brownian dynamics, inflow and
  removal (:class:`~ekstretch.physics.world.World`);
* :mod:`~ekstretch.physics.scene` — one exposure's point emitters and its ground truth
  (:func:`~ekstretch.physics.scene.exposure_scene`, :class:`FrameTruth`);
* :mod:`~ekstretch.physics.render` — PSF and sensor noise
  (:class:`~ekstretch.physics.render.Renderer`);
* :mod:`~ekstretch.physics.camera_timing` — ROI, exposure, frame sequence and dropped
  frames (:class:`~ekstretch.physics.camera_timing.CameraTiming`).

Camera timing, frame n (0-based, after ``start_sequence`` at t0):
exposure ``[t0 + n·frame_s, t0 + n·frame_s + exposure_s]``; the frame reaches the host at
``t_end + readout(rows) + transfer(pixels)``. Frames the host did not pick up before a newer
one was available are dropped (counted), as with a camera's newest-frame polling.

Order of the random draws of one frame (one generator, seeded once): the world's arrivals and
Brownian steps up to the end of the exposure, then the sensor noise, then the conformations
of objects that arrived during the exposure. The same seed and the same calls give the same
frames bit for bit.

Coordinates: device µm (origin at the geometric centre of the cross); sensor pixels with
``(col + 0.5, row + 0.5)`` at a pixel centre; the ground truth is given relative to the true
stagnation point, which an asymmetric device moves off the geometric centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ekstretch.clock import VirtualClock
from ekstretch.config import Settings
from ekstretch.physics.camera import SensorModel
from ekstretch.physics.camera_timing import CameraTiming, centred_roi
from ekstretch.physics.electronics import AmplifierModel, VoltageSchedule
from ekstretch.physics.field import CrossSlotGeometry, linear_coefficients, solve_field
from ekstretch.physics.fieldgrid import FieldGrid
from ekstretch.physics.render import Renderer
from ekstretch.physics.sample import Inlets
from ekstretch.physics.scene import FrameTruth, PixelMap, exposure_scene
from ekstretch.physics.world import SimObject, World

__all__ = ["FrameTruth", "SimFrame", "SimObject", "SimulatedMicroscope"]


@dataclass(frozen=True)
class SimFrame:
    """A camera frame and its timing (s, on the microscope's clock)."""

    image: np.ndarray
    frame_number: int
    t_start_s: float
    t_end_s: float
    t_available_s: float
    roi: tuple[int, int, int, int]
    truth: FrameTruth


class SimulatedMicroscope:
    """The whole device in simulation: field, electronics, sample, optics and camera.

    Args:
        settings: validated settings (device, object preset, sample, timing).
        seed: random seed (defaults to ``settings.seed``); same seed → identical run.
        inflow: whether molecules keep arriving from the inlets.
        clock: a virtual clock to share with the control loop (a new one by default).
        prefill: start with the channel holding sample at the configured concentration
            (objects placed uniformly in the cross within the simulated region); default: the
            same as ``inflow``.

    Attributes:
        world: the objects and their dynamics; ``timing``: the camera's frame sequence;
        renderer: PSF and sensor noise (see the module docstring).
    """

    def __init__(
        self,
        settings: Settings,
        seed: int | None = None,
        inflow: bool = True,
        clock: VirtualClock | None = None,
        prefill: bool | None = None,
    ) -> None:
        self.settings = settings
        dev = settings.device
        self.clock = clock or VirtualClock()
        self.rng = np.random.default_rng(settings.seed if seed is None else seed)
        g = dev.geometry
        self.geometry = CrossSlotGeometry(
            arm_width_um=g.arm_width_um,
            arm_length_um=g.arm_length_um,
            solve_half_extent_um=g.solve_half_extent_um,
            grid_um=g.grid_um,
            arm_resistance_factors=g.arm_resistance_factors,
        )
        self.field: FieldGrid = solve_field(self.geometry)
        coeffs = linear_coefficients(self.field)
        self.field_coefficients = coeffs
        #: true stagnation point (V1 = V2), device µm
        self.stagnation_um = (coeffs.stagnation_x_um, coeffs.stagnation_y_um)
        el = dev.electronics
        self.amplifier = AmplifierModel(el.v_max_V, el.amplifier_gain_V_per_V,
                                        el.slew_rate_V_per_us)
        self.voltages = VoltageSchedule(self.amplifier)
        self.pixel_um = dev.optics.pixel_um
        self.renderer = Renderer(settings)
        self.world = World(settings, self.field, self.voltages, self.rng,
                           t0_s=self.clock.now(), inflow=inflow)
        cam = dev.camera
        sz = min(settings.tracking.search_px, cam.sensor_width_px, cam.sensor_height_px)
        self.timing = CameraTiming(cam, settings.timing.exposure_s, settings.timing.frame_s,
                                   centred_roi((cam.sensor_height_px, cam.sensor_width_px), sz))
        self._pixels: tuple[tuple[int, int, int, int], PixelMap] | None = None
        if inflow if prefill is None else prefill:
            self.world.prefill()

    # ------------------------------------------------------------------ parts, read-only
    @property
    def sensor(self) -> SensorModel:
        """The camera's sensor model."""
        return self.renderer.sensor

    @property
    def inflow(self) -> bool:
        """Whether objects keep arriving from the inlets."""
        return self.world.inflow

    @property
    def inlets(self) -> Inlets:
        """The inflow geometry of the two compressional arms."""
        return self.world.inlets

    @property
    def density_per_um3(self) -> float:
        """Number density of the sample, objects/µm³."""
        return self.world.density_per_um3

    @property
    def objects(self) -> dict[int, SimObject]:
        """The objects in the simulation by id."""
        return self.world.objects

    @property
    def world_t_s(self) -> float:
        """World time: the objects' positions are those of this time, s."""
        return self.world.t_s

    @property
    def roi(self) -> tuple[int, int, int, int]:
        """(x0, y0, width, height), sensor px."""
        return self.timing.roi

    @property
    def exposure_s(self) -> float:
        """Exposure, s."""
        return self.timing.exposure_s

    @property
    def frame_s(self) -> float:
        """Frame period, s."""
        return self.timing.frame_s

    @property
    def frames_delivered(self) -> int:
        """Frames handed to the host."""
        return self.timing.frames_delivered

    @property
    def dropped_frames(self) -> int:
        """Frames superseded before the host asked for one."""
        return self.timing.dropped_frames

    @property
    def readout_s(self) -> float:
        """Rolling readout time of the current ROI, s."""
        return self.timing.readout_s

    @property
    def transfer_s(self) -> float:
        """Host transfer time of one frame of the current ROI, s."""
        return self.timing.transfer_s

    # ------------------------------------------------------------------ coordinates
    @property
    def sensor_shape(self) -> tuple[int, int]:
        """(height, width) of the sensor, px."""
        return self.timing.sensor_shape

    def device_to_sensor_px(self, x_um, y_um):
        """Device µm → sensor pixel coordinates (col, row), continuous."""
        cam = self.settings.device.camera
        ox, oy = cam.view_offset_um
        col = (np.asarray(x_um) - ox) / self.pixel_um + cam.sensor_width_px / 2
        row = (np.asarray(y_um) - oy) / self.pixel_um + cam.sensor_height_px / 2
        return col, row

    def sensor_px_to_device(self, col, row):
        """Sensor pixel coordinates (col, row) → device µm."""
        cam = self.settings.device.camera
        ox, oy = cam.view_offset_um
        x = (np.asarray(col) - cam.sensor_width_px / 2) * self.pixel_um + ox
        y = (np.asarray(row) - cam.sensor_height_px / 2) * self.pixel_um + oy
        return x, y

    @property
    def stagnation_px(self) -> tuple[float, float]:
        """True stagnation point in sensor pixels (col, row) — for tests; real runs calibrate."""
        c, r = self.device_to_sensor_px(*self.stagnation_um)
        return float(c), float(r)

    def _pixel_map(self) -> PixelMap:
        """Device µm → ROI px for the current ROI (made again when the ROI changes)."""
        roi = self.timing.roi
        if self._pixels is None or self._pixels[0] != roi:
            cam = self.settings.device.camera
            ox, oy = cam.view_offset_um
            self._pixels = (roi, PixelMap(float(ox), float(oy), self.pixel_um,
                                          cam.sensor_width_px / 2, cam.sensor_height_px / 2,
                                          float(roi[0]), float(roi[1])))
        return self._pixels[1]

    # ------------------------------------------------------------------ camera control
    def set_roi(self, x0: int, y0: int, width: int, height: int) -> None:
        """Set the camera ROI in sensor pixels (stops a running sequence)."""
        self.timing.set_roi(x0, y0, width, height)

    def set_exposure(self, exposure_s: float, frame_s: float | None = None) -> None:
        """Set exposure (and optionally frame period), s; exposure ≤ frame."""
        self.timing.set_exposure(exposure_s, frame_s)

    def start_sequence(self) -> None:
        """Start continuous acquisition now (its first frame begins exposing at clock.now()).

        Frame numbers keep counting across sequences (like a camera's image counter)."""
        self.timing.start(max(self.clock.now(), self.world.t_s))

    def stop_sequence(self) -> None:
        """Stop acquisition."""
        self.timing.stop()

    # ------------------------------------------------------------------ voltages
    def write_voltages(self, v1: float, v2: float) -> tuple[float, float]:
        """Electrode voltages, acting from clock.now(); returns what the amplifier produces."""
        return self.voltages.write(max(self.clock.now(), self.world.t_s), v1, v2)

    # ------------------------------------------------------------------ objects
    def add_object(
        self,
        x_um: float,
        y_um: float,
        preset: str | None = None,
        relative_to_stagnation: bool = True,
        broken: bool = False,
        fraction: float = 1.0,
    ) -> int:
        """Place a bead or an equilibrium DNA coil; returns its id.

        Position in µm, relative to the true stagnation point by default. ``fraction`` < 1
        makes a broken fragment of that fraction of the contour.
        """
        if relative_to_stagnation:
            x_um += self.stagnation_um[0]
            y_um += self.stagnation_um[1]
        return self.world.add_object(np.array([x_um, y_um]), preset, broken, fraction)

    def remove_object(self, object_id: int) -> None:
        """Take an object out of the simulation."""
        self.world.remove_object(object_id)

    def clear_objects(self) -> None:
        """Remove all objects."""
        self.world.clear_objects()

    # ------------------------------------------------------------------ time
    def advance_to(self, t_s: float) -> None:
        """Advance the world (without imaging) to time t_s ≥ world time."""
        if t_s > self.world.t_s:
            self.world.integrate(t_s)
        self.clock.sleep_until(t_s)

    # ------------------------------------------------------------------ imaging
    def next_frame(self) -> SimFrame:
        """Advance to the end of the next frame's exposure and return it.

        Starts a sequence if none is running. The clock moves to the frame's availability
        time if it is behind it. Frames that became available before ``clock.now()`` and were
        superseded are dropped.
        """
        if not self.timing.running:
            self.start_sequence()
        n, t_start, t_end = self.timing.next_exposure(self.clock.now(), self.world.t_s)
        if t_start > self.world.t_s:
            self.advance_to(t_start)
        image, truth = self._expose(t_start, t_end)
        frame_number, t_avail = self.timing.delivered(n, t_end)
        self.clock.sleep_until(t_avail)
        return SimFrame(image, frame_number, t_start, t_end, t_avail, self.roi, truth)

    def _expose(self, t_start: float, t_end: float) -> tuple[np.ndarray, FrameTruth]:
        world = self.world
        k = self.settings.timing.blur_samples
        # midpoints of np.linspace(t_start, t_end, k + 1), computed the same way
        step = (t_end - t_start) / k
        edges = [i * step + t_start for i in range(k)] + [t_end]
        mids = np.array([0.5 * (edges[i] + edges[i + 1]) for i in range(k)])
        world.integrate(t_start)
        # the exposure's voltage segments; their time average is VoltageSchedule.mean's
        segs = self.voltages.segments(t_start, t_end)
        self.voltages.forget_before(t_start)
        if segs:
            total = sum(e - s for s, e, _, _ in segs)
            v1m = sum((e - s) * a for s, e, a, _ in segs) / total
            v2m = sum((e - s) * b for s, e, _, b in segs) / total
        else:
            v1m, v2m = self.voltages.at(t_start)
        p, bead_samples, chain_samples = world.sample_exposure(t_start, t_end, mids, segs)
        exp_s = t_end - t_start
        bleach_rate = self.settings.device.optics.photobleach_rate_per_s
        if bleach_rate == 0.0:
            bright = p.photons_per_s  # exp(−0·t) = 1 exactly
        else:
            lit = world.illuminated_s(p.bead_idx + p.chain_idx)
            bright = p.photons_per_s * np.exp(-bleach_rate * lit)
        scene = exposure_scene(p, bead_samples, chain_samples, bright * exp_s,
                               self._pixel_map(), self.stagnation_um, (v1m, v2m),
                               p.chain_pos)  # the world is at t_end: the chains' last beads
        image = self.renderer.frame(scene.emitters_xy_px, scene.photons, self.roi, exp_s,
                                    self.rng)
        world.illuminate(exp_s)
        world.join_arrivals()
        return image, scene.truth

    def long_exposure(self, duration_s: float, v1: float, v2: float) -> np.ndarray:
        """A long exposure (the paper's streak image): the sum of consecutive frames over
        duration_s at constant voltages, as float ADU above offset."""
        self.write_voltages(v1, v2)
        n = max(1, int(round(duration_s / self.frame_s)))
        acc = self.next_frame().image.astype(np.float64) - self.sensor.offset_adu
        for _ in range(n - 1):
            acc += self.next_frame().image.astype(np.float64) - self.sensor.offset_adu
        return acc
