"""Image stacks as OME-TIFF, readable by Fiji, napari and tifffile."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import tifffile


def write_ome_tiff(
    path: str | Path,
    frames: Iterable[np.ndarray],
    n_frames: int,
    shape_yx: tuple[int, int],
    pixel_um: float,
    frame_s: float,
) -> int:
    """Stream frames (uint16, shape_yx) into an OME-TIFF (axes TYX) without holding them all.

    ``frames`` may be a generator that produces each frame as it is simulated or acquired.
    Writes to a temporary name and renames on success, so a partial file never masquerades as
    a complete one. Returns the number of frames written.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    count = 0

    def counted() -> Iterable[np.ndarray]:
        nonlocal count
        for f in frames:
            if f.shape != shape_yx:
                raise ValueError(f"frame shape {f.shape} differs from the stack's {shape_yx}")
            count += 1
            yield np.asarray(f, dtype=np.uint16)

    metadata = {
        "axes": "TYX",
        "PhysicalSizeX": pixel_um,
        "PhysicalSizeXUnit": "µm",
        "PhysicalSizeY": pixel_um,
        "PhysicalSizeYUnit": "µm",
        "TimeIncrement": frame_s,
        "TimeIncrementUnit": "s",
    }
    with tifffile.TiffWriter(tmp, ome=True, bigtiff=True) as tif:
        tif.write(counted(), shape=(n_frames, *shape_yx), dtype="uint16", metadata=metadata)
    if count != n_frames:
        raise RuntimeError(f"expected {n_frames} frames, got {count}")
    tmp.replace(path)
    return count
