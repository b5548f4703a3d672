"""Classifiers for the sort protocol: features of a stretched molecule → left or right.

One interface (:class:`Classifier`): ``classify(features) -> Decision``, where ``features`` is
the dict the sort protocol measures on each stretched molecule (see :data:`FEATURES`; µm, ADU,
s). Built in:

``extension`` (default)
    maximum projected extension along x while stretching, ``max_extension_um``;
``intensity``
    mean total intensity of the molecule at the screen, ``intensity`` (ADU per exposure);
``shape``
    aspect ratio of the stretched molecule, ``aspect_ratio`` (principal lengths, major/minor);

each a :class:`ThresholdClassifier`: below the threshold → one side, at or above → the other.
The default threshold is the geometric mean of the values the two classes are expected to show
(:func:`expected_features`), e.g. λ ≈ 8 µm and T4 ≈ 63 µm at 50 V in the twin → 22 µm.

A user's function (:class:`UserFunctionClassifier`) is named ``package.module:function`` (an
importable module) or ``path/to/file.py:function``. It is called with a copy of the features
dict and returns ``'left'`` or ``'right'``, or a ``(side, label)`` pair. A function that cannot
be loaded raises :class:`ClassifierError` before anything runs; one that raises or returns
something else on a molecule raises :class:`ClassificationError` — the protocol then releases
that molecule unsorted and logs the message.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from scipy.optimize import brentq

Side = Literal["left", "right"]
SIDES: tuple[str, str] = ("left", "right")

FEATURES: dict[str, str] = {
    "max_extension_um": "maximum projected extension along x while stretching, µm",
    "final_extension_um": "median extension over the last history_s of the stretch, µm",
    "mean_extension_um": "mean extension over the stretch, µm",
    "extension_y_um": "median projected extension along y over the last history_s, µm",
    "aspect_ratio": "median major/minor principal length over the last history_s",
    "intensity": "mean total intensity at the screen, ADU per exposure",
    "stretched_intensity": "median total intensity while stretching, ADU per exposure",
    "stretch_s": "time spent stretching before the decision, s",
    "n_frames": "tracked frames of the stretch",
}
"""Features the sort protocol passes to a classifier (name → meaning, units)."""

BUILTIN: dict[str, str] = {
    "extension": "max_extension_um",
    "intensity": "intensity",
    "shape": "aspect_ratio",
}
"""Built-in classifier names → the feature they threshold."""

STRAND_WIDTH_UM = 1.9
"""Projected width (minor principal length) of a stretched DNA strand in the twin's images, µm
[est: measured on T4 stretched at 50 V in the twin, major/minor ≈ 32 at 62 µm; the PSF
(σ 0.3 µm) and the strand's lateral fluctuations cut at the tracker's threshold]; used only for
the default ``shape`` threshold."""


class ClassifierError(ValueError):
    """A classifier cannot be built (unknown name, unloadable user function, bad threshold)."""


class ClassificationError(RuntimeError):
    """A classifier failed on one molecule (it raised, or returned something unusable)."""


@dataclass(frozen=True)
class Decision:
    """A classifier's answer for one molecule.

    Attributes:
        side: 'left' (towards the −x outlet) or 'right' (+x).
        label: the class name (e.g. a preset, 'lambda'), or the side when there is none.
        reason: one line saying why (logged).
    """

    side: str
    label: str
    reason: str


class Classifier(Protocol):
    """Features of one stretched molecule → :class:`Decision`."""

    @property
    def name(self) -> str:
        """The classifier's name (recorded in the dataset)."""
        ...

    @property
    def uses(self) -> tuple[str, ...]:
        """The features the decision depends on (recorded with it; empty: unknown, all passed)."""
        ...

    def classify(self, features: Mapping[str, float]) -> Decision:
        """Decide; raises :class:`ClassificationError` when no decision can be made."""
        ...


@dataclass(frozen=True)
class ThresholdClassifier:
    """``feature < threshold`` → ``below`` side, otherwise ``above`` side.

    Attributes:
        feature: key of the features dict.
        threshold: in the feature's units.
        below_side, above_side: the two sides (different).
        below_label, above_label: class names reported for them.
        name: classifier name (for the dataset).
    """

    feature: str
    threshold: float
    below_side: str = "left"
    above_side: str = "right"
    below_label: str = "below"
    above_label: str = "above"
    name: str = "threshold"

    def __post_init__(self) -> None:
        if not math.isfinite(self.threshold):
            raise ClassifierError(f"threshold for {self.feature} must be finite, got "
                                  f"{self.threshold}")
        if {self.below_side, self.above_side} != set(SIDES):
            raise ClassifierError(f"below_side/above_side must be 'left' and 'right' (one each), "
                                  f"got {self.below_side!r}/{self.above_side!r}")

    @property
    def uses(self) -> tuple[str, ...]:
        """The one feature thresholded."""
        return (self.feature,)

    def classify(self, features: Mapping[str, float]) -> Decision:
        """Compare the feature with the threshold."""
        v = features.get(self.feature, math.nan)
        try:
            v = float(v)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            raise ClassificationError(f"{self.name}: feature {self.feature} not measured "
                                      f"({features.get(self.feature)!r})")
        if v < self.threshold:
            return Decision(self.below_side, self.below_label,
                            f"{self.feature} {v:.3g} < {self.threshold:.3g}")
        return Decision(self.above_side, self.above_label,
                        f"{self.feature} {v:.3g} ≥ {self.threshold:.3g}")


@dataclass
class UserFunctionClassifier:
    """A user's Python function ``f(features: dict) -> 'left' | 'right' | (side, label)``.

    Args:
        spec: ``package.module:function`` or ``path/to/file.py:function``.
        func: the loaded function (filled by :meth:`load`).
    """

    spec: str
    func: Callable[[dict[str, float]], Any] | None = None

    @property
    def name(self) -> str:
        """The spec, as given."""
        return self.spec

    @property
    def uses(self) -> tuple[str, ...]:
        """Unknown: the function gets every feature."""
        return ()

    @classmethod
    def load(cls, spec: str) -> UserFunctionClassifier:
        """Import the function; :class:`ClassifierError` says what is wrong if it cannot."""
        return cls(spec, load_function(spec))

    def classify(self, features: Mapping[str, float]) -> Decision:
        """Call the function; its exceptions and bad answers become ClassificationError."""
        if self.func is None:
            self.func = load_function(self.spec)
        try:
            out = self.func(dict(features))
        except Exception as exc:  # noqa: BLE001 - a user's code may raise anything
            raise ClassificationError(
                f"user classifier {self.spec} raised {type(exc).__name__}: {exc}") from exc
        label: Any = None
        if isinstance(out, tuple | list) and len(out) == 2:
            out, label = out
        if not isinstance(out, str) or out not in SIDES:
            raise ClassificationError(
                f"user classifier {self.spec} returned {out!r}; expected 'left' or 'right' "
                "(or a (side, label) pair)")
        label = out if label is None else str(label)
        return Decision(out, label, f"{self.spec} → {out}")


def load_function(spec: str) -> Callable[..., Any]:
    """``module:function`` or ``file.py:function`` → the callable.

    Raises:
        ClassifierError: malformed spec, missing file or module, import error in it, no such
            function, or not callable — naming the spec and the cause.
    """
    mod_part, sep, fn_name = spec.rpartition(":")
    if not sep or not mod_part or not fn_name:
        raise ClassifierError(
            f"classifier {spec!r}: use a built-in name ({', '.join(BUILTIN)}), "
            "'package.module:function' or 'path/to/file.py:function'")
    if mod_part.endswith(".py") or "/" in mod_part or "\\" in mod_part:
        path = Path(mod_part).expanduser()
        if not path.is_file():
            raise ClassifierError(f"classifier {spec!r}: file {path} not found")
        mod_name = f"ekstretch_user_classifier_{abs(hash(str(path.resolve())))}"
        loader_spec = importlib.util.spec_from_file_location(mod_name, path)
        if loader_spec is None or loader_spec.loader is None:
            raise ClassifierError(f"classifier {spec!r}: cannot load {path} as Python")
        module = importlib.util.module_from_spec(loader_spec)
        try:
            sys.modules[mod_name] = module
            loader_spec.loader.exec_module(module)
        except Exception as exc:  # noqa: BLE001 - report any error in the user's file
            sys.modules.pop(mod_name, None)
            raise ClassifierError(f"classifier {spec!r}: importing {path} failed: "
                                  f"{type(exc).__name__}: {exc}") from exc
    else:
        try:
            module = importlib.import_module(mod_part)
        except Exception as exc:  # noqa: BLE001 - ModuleNotFoundError or an error inside
            raise ClassifierError(f"classifier {spec!r}: cannot import module {mod_part!r}: "
                                  f"{type(exc).__name__}: {exc}") from exc
    fn = getattr(module, fn_name, None)
    if fn is None:
        raise ClassifierError(f"classifier {spec!r}: {mod_part} has no function {fn_name!r}")
    if not callable(fn):
        raise ClassifierError(f"classifier {spec!r}: {fn_name} is not callable")
    return fn


# ============================================================================ expectations
def expected_extension_um(obj: Any, strain_rate_per_s: float) -> float:
    """Steady projected extension of an intact DNA molecule in elongational flow, µm.

    Marko–Siggia dumbbell: a chain of contour L and persistence length P with the low-force
    stiffness k₀ = 3kT/(2PL) and ⟨x²⟩ relaxation time τ; in a flow of strain rate ε̇ the
    steady extension z = x/L solves ``[1/(4(1−z)²) − 1/4 + z] / (1.5 z) = 2 Wi`` with
    Wi = ε̇τ (coil–stretch at Wi = ½). Below it the coil size √(2PL/3) is returned. In the
    twin at 50 V (ε̇ ≈ 0.8 /s) this gives λ 7.7 µm and T4 63 µm (measured ≈ 8 and ≈ 62 µm).

    Args:
        obj: an ObjectConfig (``contour_length_um``, ``persistence_length_um``,
            ``relaxation_time_s``; beads: their diameter is returned).
        strain_rate_per_s: ε̇, 1/s.
    """
    if obj.kind != "dna":
        return float(obj.diameter_um)
    L, P = obj.contour_length_um, obj.persistence_length_um
    coil = math.sqrt(2 * P * L / 3)
    two_wi = 2 * abs(strain_rate_per_s) * obj.relaxation_time_s
    if two_wi <= 1.0:
        return coil

    def g(z: float) -> float:
        return (0.25 / (1 - z) ** 2 - 0.25 + z) / (1.5 * z) - two_wi

    z = brentq(g, 1e-9, 1 - 1e-9)
    return max(z * L, coil)


def intact_intensity_adu(obj: Any, settings: Any) -> float:
    """Total background-subtracted intensity of an intact object in one exposure, ADU."""
    cam = settings.device.camera
    return obj.brightness_photons_per_s * settings.timing.exposure_s * cam.qe / cam.gain_e_per_adu


def expected_features(obj: Any, settings: Any, strain_rate_per_s: float) -> dict[str, float]:
    """What the built-in classifiers expect of an intact object (µm, ADU, ratio)."""
    ext = expected_extension_um(obj, strain_rate_per_s)
    return {
        "max_extension_um": ext,
        "intensity": intact_intensity_adu(obj, settings),
        "aspect_ratio": max(ext / STRAND_WIDTH_UM, 1.0),
    }


@dataclass(frozen=True)
class ClassPlan:
    """Which preset goes to which side, from the expected features.

    Attributes:
        side_of_class: preset → 'left'/'right' (the ground truth side of each preset).
        expected: preset → expected features.
    """

    side_of_class: dict[str, str]
    expected: dict[str, dict[str, float]]


def make_classifier(
    kind: str,
    plan: ClassPlan | None = None,
    threshold: float | None = None,
) -> Classifier:
    """A classifier by name (``extension``, ``intensity``, ``shape``) or user function spec.

    For the built-ins, ``plan`` (two presets, one per side) gives the default threshold — the
    geometric mean of the two expected values — and the class labels; the side with the larger
    expected value is the ``above`` side. Without a plan the threshold is required and the
    larger values go right.

    Raises:
        ClassifierError: unknown name, missing threshold, unloadable user function.
    """
    if kind in BUILTIN:
        feature = BUILTIN[kind]
        below_side, above_side, below_label, above_label = "left", "right", "below", "above"
        if plan is not None and len(plan.expected) == 2:
            (a, ea), (b, eb) = sorted(plan.expected.items(), key=lambda kv: kv[1][feature])
            if plan.side_of_class[a] == plan.side_of_class[b]:
                raise ClassifierError(f"presets {a} and {b} are both sent {plan.side_of_class[a]}")
            below_side, above_side = plan.side_of_class[a], plan.side_of_class[b]
            below_label, above_label = a, b
            if threshold is None:
                lo, hi = ea[feature], eb[feature]
                if not (lo > 0 and hi > lo):
                    raise ClassifierError(
                        f"{kind}: the presets {a} and {b} are not separable by {feature} "
                        f"(expected {lo:.3g} and {hi:.3g}); give a threshold")
                threshold = math.sqrt(lo * hi)
        if threshold is None:
            raise ClassifierError(f"classifier {kind!r} needs a threshold ({feature}) unless "
                                  "the mixture names exactly two presets")
        return ThresholdClassifier(feature, float(threshold), below_side, above_side,
                                   below_label, above_label, name=kind)
    if ":" in kind:
        return UserFunctionClassifier.load(kind)
    raise ClassifierError(f"unknown classifier {kind!r}; use one of {', '.join(BUILTIN)}, "
                          "'package.module:function' or 'path/to/file.py:function'")


def plan_for_mixture(
    mixture: Mapping[str, float],
    settings: Any,
    strain_rate_per_s: float,
    long_side: str = "right",
    sides: Mapping[str, str] | None = None,
) -> ClassPlan:
    """Expected features of each preset and its side: by default the presets sorted by
    expected extension, the longest ``long_side`` and the others the opposite side;
    ``sides`` (preset → side) overrides."""
    from ekstretch.config import settings_for_preset

    if long_side not in SIDES:
        raise ClassifierError(f"long_side must be 'left' or 'right', got {long_side!r}")
    expected: dict[str, dict[str, float]] = {}
    for name in mixture:
        obj = settings.object if name == settings.object.name else settings_for_preset(
            name, settings)
        expected[name] = expected_features(obj, settings, strain_rate_per_s)
    order = sorted(expected, key=lambda n: expected[n]["max_extension_um"])
    short_side = SIDES[1 - SIDES.index(long_side)]
    side_of = {n: (long_side if n == order[-1] else short_side) for n in order}
    for n, sd in (sides or {}).items():
        if n not in expected:
            raise ClassifierError(f"sides names {n!r}, not in the mixture {sorted(expected)}")
        if sd not in SIDES:
            raise ClassifierError(f"sides[{n!r}] = {sd!r}: must be 'left' or 'right'")
        side_of[n] = sd
    return ClassPlan(side_of, expected)
