"""One result type for every fit of the analysis core: a value with its uncertainty, or a
failure with its reason — never a number that is not one.

:class:`FitResult` carries ``ok``, the fitted ``params`` with their 1-σ ``stderr`` (same keys),
a ``reason`` when the fit failed, and ``method``: how the uncertainty was obtained (e.g.
"covariance of the Whittle fit, scaled by the residual scatter"). A failed fit has empty
``params``/``stderr``; its reason names the check that failed and the offending numbers.

:func:`checked` applies the checks every fit shares — finite values, finite positive errors,
error smaller than the value (for parameters that must be positive), optional per-parameter
bounds — and turns a candidate into an accepted or a failed result. Pure; no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["FitFailedError", "FitResult", "checked", "covariance_stderr", "failed"]


class FitFailedError(ValueError):
    """Raised by the fits that (on request) raise instead of returning a failed result."""


@dataclass(frozen=True)
class FitResult:
    """A fit: parameters with 1-σ uncertainties, or a failure with its reason.

    Attributes:
        ok: whether the fit passed its validity checks.
        params: name (with unit) → value; empty when ``ok`` is False.
        stderr: name → 1-σ standard error (same keys as ``params``).
        reason: why the fit failed (None when ``ok``).
        method: how ``stderr`` was estimated.
    """

    ok: bool
    params: dict[str, float] = field(default_factory=dict)
    stderr: dict[str, float] = field(default_factory=dict)
    reason: str | None = None
    method: str = ""

    def value(self, name: str) -> float:
        """The parameter, or NaN when the fit failed or has no such parameter."""
        return float(self.params.get(name, math.nan)) if self.ok else math.nan

    def error(self, name: str) -> float:
        """Its standard error, or NaN when the fit failed."""
        return float(self.stderr.get(name, math.nan)) if self.ok else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly: ``{"ok", "reason", "method", name: value, name_err: error, ...}``
        (values None when the fit failed)."""
        out: dict[str, Any] = {"ok": self.ok, "reason": self.reason, "method": self.method}
        for k, v in self.params.items():
            out[k] = _finite_or_none(v)
            out[f"{k}_err"] = _finite_or_none(self.stderr.get(k, math.nan))
        return out


def _finite_or_none(v: float) -> float | None:
    x = float(v)
    return x if math.isfinite(x) else None


def failed(reason: str, method: str = "") -> FitResult:
    """A failed fit with ``reason``."""
    return FitResult(False, {}, {}, reason, method)


def checked(
    params: Mapping[str, float],
    stderr: Mapping[str, float],
    method: str,
    positive: tuple[str, ...] = (),
    bounds: Mapping[str, tuple[float, float, str]] | None = None,
    precise: tuple[str, ...] | None = None,
) -> FitResult:
    """Validate a candidate fit.

    Checks, in order: every value finite (no overflow); parameters in ``positive`` > 0;
    ``bounds[name] = (lo, hi, what)`` with ``lo ≤ value ≤ hi`` (``what`` names the range in
    the reason, e.g. "the Nyquist frequency"); every error finite (a regular covariance); the
    error of every parameter in ``precise`` (default: ``positive``) smaller than its
    magnitude.
    """
    p = {k: float(v) for k, v in params.items()}
    e = {k: float(stderr.get(k, math.nan)) for k in p}
    for k, v in p.items():
        if not math.isfinite(v):
            return failed(f"{k} is not finite ({v})", method)
    for k in positive:
        if not p[k] > 0:
            return failed(f"{k} = {p[k]:.4g} is not positive", method)
    for k, (lo, hi, what) in (bounds or {}).items():
        if not lo <= p[k] <= hi:
            side = "above" if p[k] > hi else "below"
            limit = hi if p[k] > hi else lo
            return failed(f"{k} = {p[k]:.4g} is {side} {what} ({limit:.4g})", method)
    for k in p:
        if not (math.isfinite(e[k]) and e[k] >= 0):
            return failed(f"no finite uncertainty for {k} (singular or degenerate fit)", method)
    for k in positive if precise is None else precise:
        if not e[k] < abs(p[k]):
            return failed(f"{k} = {p[k]:.4g} ± {e[k]:.4g}: the error is not smaller than the "
                          "value", method)
    return FitResult(True, p, e, None, method)


def covariance_stderr(jac: npt.ArrayLike, residual_variance: float) -> npt.NDArray[np.float64]:
    """1-σ errors ``√diag((JᵀJ)⁻¹ s²)`` of a least-squares fit with Jacobian ``jac`` (n × p)
    and residual variance ``s²``; ``inf`` for a singular or ill-conditioned ``JᵀJ``
    (condition number > 1e14): the parameters are then not determined by the data."""
    j = np.asarray(jac, dtype=float)
    npar = j.shape[1]
    if not (np.all(np.isfinite(j)) and math.isfinite(residual_variance)):
        return np.full(npar, math.inf)
    jtj = j.T @ j
    scale = np.sqrt(np.abs(np.diag(jtj)))
    if not np.all(scale > 0):
        return np.full(npar, math.inf)
    norm = jtj / np.outer(scale, scale)
    if np.linalg.cond(norm) > 1e14:
        return np.full(npar, math.inf)
    cov = np.linalg.inv(norm) / np.outer(scale, scale) * residual_variance
    d = np.diag(cov)
    return np.where(d >= 0, np.sqrt(np.abs(d)), math.inf)
