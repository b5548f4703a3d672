"""Ground-truth conformation labels of a bead chain (the twin's true DNA), frame by frame.

The classes are those of Perkins, Smith & Chu (Science 276, 2016, 1997) for DNA stretching
in elongational flow, coarse-grained as the paper does ("coarse": unfolded / folded / coiled):

=============  ========  ==============================================================
label          coarse    meaning
=============  ========  ==============================================================
dumbbell       unfolded  both ends hold a coiled blob of contour, the middle is a strand
half-dumbbell  unfolded  one end holds a blob
extended       unfolded  a strand with no blob at either end
folded         folded    the contour runs past an end and back (both arms side by side)
kinked         folded    the ends are at the tips but the contour runs backwards in between
coiled         coiled    not (yet) stretched
=============  ========  ==============================================================

The definition is the geometric rule :func:`ekstretch.analysis.summary.chain_conformation`
(the one docs/analysis.md measured the rule-based image classifier against), applied to the
chain's beads at the end of each exposure; :func:`chain_label` is that rule, and this module
adds per-frame labelling of whole molecules and the coarse mapping. Precisely, for beads
``r_0 … r_N`` (x along the stretching axis, each spring holding ``L/N`` of contour ``L``):

1. ``coiled``: the projected extension ``E = max x − min x`` is below 3 µm or below 0.15 L;
2. ``folded``: both ends on the same side of the centre of mass in x, or (oriented so that
   ``x_0 < x_N``) an end at least 2.5 µm inside the extent (``x_0 − min x`` or
   ``max x − x_N`` ≥ 2.5 µm);
3. ``kinked``: the largest backward run of x along the contour (``max_i (max_{j≤i} x_j − x_i)``)
   is at least 2.5 µm;
4. otherwise each end is *coiled* when the contour lying within 1.5 µm of that tip (segments
   spreading their contour uniformly over their x-projection) exceeds 1.5 µm — what a straight
   strand would hold — by at least 0.05 L: two coiled ends → ``dumbbell``, one →
   ``half-dumbbell``, none → ``extended``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import numpy.typing as npt

from ekstretch.analysis.summary import chain_conformation

CLASSES: tuple[str, ...] = ("dumbbell", "half-dumbbell", "extended", "folded", "kinked",
                            "coiled")
"""The six exact classes, in the order of the model's probability columns."""

COARSE: dict[str, str] = {
    "dumbbell": "unfolded", "half-dumbbell": "unfolded", "extended": "unfolded",
    "folded": "folded", "kinked": "folded", "coiled": "coiled",
}
"""Exact class → coarse class (the paper's unfolded / folded / coiled)."""

COARSE_CLASSES: tuple[str, ...] = ("unfolded", "folded", "coiled")


def chain_label(nodes_um: npt.ArrayLike, contour_um: float) -> str:
    """The conformation of one chain (N+1 beads in contour order, (N+1, 2) µm) of contour
    ``contour_um``; see the module docstring for the rule."""
    return chain_conformation(nodes_um, contour_um)


def chain_labels(chains_um: Iterable[npt.ArrayLike], contour_um: float) -> list[str]:
    """:func:`chain_label` of each chain of a sequence (frames of one molecule)."""
    return [chain_label(c, contour_um) for c in chains_um]


def coarse(labels: Iterable[str]) -> list[str]:
    """Coarse class of each label (``unclassified`` stays as it is)."""
    return [COARSE.get(lab, lab) for lab in labels]


def as_labels(values: Iterable[object]) -> np.ndarray:
    """Labels (a pandas column, a list) as a numpy ``str`` array, missing ones as ``"nan"``.
    (Not ``Series.to_numpy(str)``: on a pandas 3 string column with a missing value it cuts
    every label to its first character.)"""
    return np.asarray([str(v) for v in values], dtype=str)


def class_index(labels: Iterable[str]) -> np.ndarray:
    """Index of each label in :data:`CLASSES` (ValueError for an unknown label)."""
    idx = {c: i for i, c in enumerate(CLASSES)}
    try:
        return np.array([idx[lab] for lab in labels], dtype=np.int64)
    except KeyError as exc:
        raise ValueError(f"unknown conformation label {exc.args[0]!r}; "
                         f"known: {', '.join(CLASSES)}") from None
