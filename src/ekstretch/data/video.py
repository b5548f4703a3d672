"""Image stacks as OME-TIFF that OME readers (Bio-Formats/Fiji, napari, tifffile, ome-types)
and plain ImageJ open as a calibrated time series.

One file carries both descriptions, in the first IFD, in this order (as Micro-Manager does):

1. ``ImageDescription`` #1: the OME-XML — axes ``TYX`` (``DimensionOrder="XYCZT"``,
   ``SizeT = n_frames``), ``PhysicalSizeX/Y`` in µm, ``TimeIncrement`` in s, and one
   ``Plane`` per frame with ``DeltaT`` (the frame's time stamp, s) and ``ExposureTime`` (s).
   OME readers take the first ImageDescription.
2. ``ImageDescription`` #2: an ImageJ hyperstack description (``images = frames = n_frames``,
   ``hyperstack=true``, ``unit=micron``, ``finterval`` = frame interval in s). ImageJ's own
   TIFF reader keeps the last ImageDescription it meets, so plain ImageJ opens a T-stack with
   the frame interval and the µm scale.

Resolution tags: ``XResolution = YResolution = 1 / pixel_um`` pixels per µm with
``ResolutionUnit = NONE`` (ImageJ's convention: the unit is the description's ``unit``).
Classic TIFF unless the pixel data exceed 3.9 GB (then BigTIFF, which needs a recent ImageJ).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import tifffile

__all__ = ["imagej_description", "write_ome_tiff"]

_CLASSIC_TIFF_MAX_BYTES = 3_900_000_000


def imagej_description(n_frames: int, frame_s: float) -> str:
    """The ImageJ hyperstack description of a single-channel T-stack (µm, s)."""
    return (
        f"ImageJ=1.11a\nimages={n_frames}\nframes={n_frames}\nhyperstack=true\n"
        f"unit=micron\nfinterval={frame_s!r}\nloop=false\n"
    )


def _per_frame(name: str, values: float | Sequence[float] | None, n: int,
               default: Sequence[float]) -> list[float]:
    if values is None:
        return [float(v) for v in default]
    if np.ndim(values) == 0:
        out = [float(values)] * n  # type: ignore[arg-type]
    else:
        out = [float(v) for v in values]  # type: ignore[union-attr]
    if len(out) != n:
        raise ValueError(f"{name} must have one value per frame ({n}), got {len(out)}")
    if not all(math.isfinite(v) and v >= 0 for v in out):
        raise ValueError(f"{name} must be finite and >= 0 (s)")
    return out


def write_ome_tiff(
    path: str | Path,
    frames: Iterable[np.ndarray],
    n_frames: int,
    shape_yx: tuple[int, int],
    pixel_um: float,
    frame_s: float,
    *,
    timestamps_s: Sequence[float] | None = None,
    exposure_s: float | Sequence[float] | None = None,
) -> int:
    """Stream frames (uint16, shape_yx) into an OME-TIFF (axes TYX) without holding them all.

    ``frames`` may be a generator that produces each frame as it is simulated or acquired.
    Writes to a temporary name and renames on success, so a partial file never masquerades as
    a complete one. Returns the number of frames written.

    Args:
        path: output file (``.ome.tif``).
        frames: the frames, in order.
        n_frames: number of frames (known up front: the metadata describe them all).
        shape_yx: frame shape (rows, cols), px.
        pixel_um: sample-plane pixel size, µm.
        frame_s: frame interval, s (OME ``TimeIncrement``, ImageJ ``finterval``).
        timestamps_s: per-frame time stamps, s, written as the planes' ``DeltaT`` (default
            ``i · frame_s``).
        exposure_s: exposure time, s, one value or one per frame (planes' ``ExposureTime``;
            default: not written).

    Raises:
        ValueError: for a frame of the wrong shape, a non-positive ``pixel_um``/``frame_s``,
            or per-frame values of the wrong length.
        RuntimeError: if ``frames`` yields a different number of frames than ``n_frames``.
    """
    path = Path(path)
    if not (math.isfinite(pixel_um) and pixel_um > 0):
        raise ValueError(f"pixel_um must be a finite number > 0 (µm), got {pixel_um!r}")
    if not (math.isfinite(frame_s) and frame_s > 0):
        raise ValueError(f"frame_s must be a finite number > 0 (s), got {frame_s!r}")
    stamps = _per_frame("timestamps_s", timestamps_s, n_frames,
                        [i * frame_s for i in range(n_frames)])
    tmp = path.with_name(path.name + ".partial")
    count = 0

    def counted() -> Iterator[np.ndarray]:
        nonlocal count
        for f in frames:
            if f.shape != shape_yx:
                raise ValueError(f"frame shape {f.shape} differs from the stack's {shape_yx}")
            count += 1
            yield np.asarray(f, dtype=np.uint16)

    plane: dict[str, list] = {"DeltaT": stamps, "DeltaTUnit": ["s"] * n_frames}
    if exposure_s is not None:
        plane["ExposureTime"] = _per_frame("exposure_s", exposure_s, n_frames, [])
        plane["ExposureTimeUnit"] = ["s"] * n_frames
    h, w = (int(v) for v in shape_yx)
    ome = tifffile.OmeXml()
    ome.addimage(
        "uint16", (n_frames, h, w), (n_frames, 1, 1, h, w, 1), axes="TYX",
        PhysicalSizeX=pixel_um, PhysicalSizeXUnit="µm",
        PhysicalSizeY=pixel_um, PhysicalSizeYUnit="µm",
        TimeIncrement=frame_s, TimeIncrementUnit="s", Plane=plane,
    )  # fmt: skip
    descriptions = [  # the OME-XML first (OME readers), the ImageJ description last (ImageJ)
        (270, 2, 0, ome.tostring(declaration=True).encode("utf-8"), True),
        (270, 2, 0, imagej_description(n_frames, frame_s).encode("ascii"), True),
    ]
    res = 1.0 / pixel_um
    bigtiff = n_frames * h * w * 2 > _CLASSIC_TIFF_MAX_BYTES
    # ome=False: the OME-XML is ours (tifffile would write a single description)
    try:
        with tifffile.TiffWriter(tmp, ome=False, bigtiff=bigtiff) as tif:
            tif.write(
                counted(), shape=(n_frames, h, w), dtype="uint16", metadata=None,
                photometric="minisblack",  # 3 or 4 frames are not RGB
                resolution=(res, res), resolutionunit=tifffile.RESUNIT.NONE,
                extratags=descriptions, contiguous=True,
            )  # fmt: skip
    except ValueError as exc:
        tmp.unlink(missing_ok=True)
        # a short iterator: tifffile says "wrong number of bytes"
        if "differs from the stack" not in str(exc) and count != n_frames:
            raise RuntimeError(f"expected {n_frames} frames, got {count}") from None
        raise
    if count != n_frames:
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"expected {n_frames} frames, got {count}")
    tmp.replace(path)
    return count
