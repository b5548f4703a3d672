"""Reading recorded image stacks (TIFF / OME-TIFF / ImageJ TIFF) safely.

:func:`read_stack` returns a single-channel time series ``(T, rows, cols)`` with the pixel size
and frame interval found in its metadata, or raises :class:`StackError` — one line naming the
file and what is wrong — for anything that is not a whole, finite stack:

* a **truncated** file (the TIFF structure — IFD chain, tag values, image strips or tiles, or
  the contiguous data of an ImageJ/OME series — points past the end of the file, or the
  OME-XML declares more planes than the file holds) is reported as truncated, with the file
  size and the offset it needed, before any metadata is interpreted;
* a file that is not a TIFF, a corrupt one, one of an unsupported pixel type, or whose
  declared size exceeds half the machine's memory;
* metadata with a non-finite or non-positive pixel size or frame interval;
* a float stack in which **no** frame is finite (all NaN / ±inf).

Frames with some non-finite pixels are reported in :attr:`StackFile.nonfinite_frames`; the
tracker reports them untracked (:func:`finite_frames`). Never a traceback, never a silent
result from garbage.
"""

from __future__ import annotations

import logging
import math
import os
import stat
import struct
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "StackError",
    "StackFile",
    "check_calibration",
    "finite_frames",
    "read_stack",
    "tiff_structure_end",
]

_LENGTH_TO_UM = {
    "µm": 1.0,
    "um": 1.0,
    "micron": 1.0,
    "microns": 1.0,
    "nm": 1e-3,
    "mm": 1e3,
    "cm": 1e4,
    "m": 1e6,
}
_TIME_TO_S = {"s": 1.0, "ms": 1e-3, "µs": 1e-6, "us": 1e-6, "ns": 1e-9, "min": 60.0, "h": 3600.0}

MAX_IFDS = 1_000_000
"""Most image file directories (pages) walked in one file."""


class StackError(ValueError):
    """A stack file cannot be used; the one-line message names the file and the problem."""


@dataclass(frozen=True)
class StackFile:
    """A stack read from disk with the calibration found in its metadata (None if absent).

    Attributes:
        data: pixels ``(T, rows, cols)``, native byte order, integer or floating dtype.
        pixel_um: pixel size in the sample plane from the metadata, µm (None: absent).
        frame_s: frame interval from the metadata, s (None: absent).
        nonfinite_frames: indices of frames holding NaN or ±inf pixels (float stacks).
    """

    data: np.ndarray
    pixel_um: float | None
    frame_s: float | None
    nonfinite_frames: tuple[int, ...] = field(default=())


def _one_line(text: str) -> str:
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                   for c in text)


# ---------------------------------------------------------------------------------------------
# TIFF structure: where does the file say its data ends?
# ---------------------------------------------------------------------------------------------

_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4,
              16: 8, 17: 8, 18: 8}
_INT_FMT = {3: "H", 4: "I", 8: "h", 9: "i", 16: "Q", 17: "q", 13: "I", 18: "Q"}
_OFFSET_TAGS = {273: 279, 324: 325}  # StripOffsets → StripByteCounts, TileOffsets → …


def tiff_structure_end(path: str | Path) -> tuple[int, int, int]:
    """``(file size, largest byte offset the TIFF structure refers to, number of IFDs)``.

    Walks the IFD chain of a classic or BigTIFF file without trusting it: every tag value
    stored out of line and every strip/tile (offset + byte count) is an extent the file must
    contain. A cycle in the chain stops the walk.

    Raises:
        StackError: not a TIFF (bad header), or an IFD that cannot be read at all.
    """
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(16)
        if len(head) < 8 or head[:2] not in (b"II", b"MM"):
            raise StackError(f"cannot read {_one_line(str(path))} as a TIFF stack: not a "
                             "TIFF file (bad header)")
        bo = "<" if head[:2] == b"II" else ">"
        version = struct.unpack(bo + "H", head[2:4])[0]
        if version == 42:
            big, ifd = False, struct.unpack(bo + "I", head[4:8])[0]
        elif version == 43 and len(head) >= 16:
            big, ifd = True, struct.unpack(bo + "Q", head[8:16])[0]
        else:
            raise StackError(f"cannot read {_one_line(str(path))} as a TIFF stack: not a "
                             f"TIFF file (version {version})")
        need = 16 if big else 8
        seen: set[int] = set()
        n_ifd = 0
        while ifd and ifd not in seen and n_ifd < MAX_IFDS:
            seen.add(ifd)
            head_len = 8 if big else 2
            if ifd + head_len > size:
                return size, ifd + head_len, n_ifd
            fh.seek(ifd)
            count = struct.unpack(bo + ("Q" if big else "H"), fh.read(head_len))[0]
            entry = 20 if big else 12
            end = ifd + head_len + count * entry + (8 if big else 4)
            need = max(need, end)
            if end > size:
                return size, need, n_ifd
            raw = fh.read(count * entry + (8 if big else 4))
            values: dict[int, tuple[int, int, int, bytes]] = {}
            for k in range(count):
                e = raw[k * entry:(k + 1) * entry]
                tag, typ = struct.unpack(bo + "HH", e[:4])
                n = struct.unpack(bo + ("Q" if big else "I"), e[4:12] if big else e[4:8])[0]
                inline = e[12:20] if big else e[8:12]
                nbytes = _TYPE_SIZE.get(typ, 1) * n
                if nbytes > len(inline):
                    off = struct.unpack(bo + ("Q" if big else "I"), inline)[0]
                    need = max(need, off + nbytes)
                    values[tag] = (typ, n, off, b"")
                else:
                    values[tag] = (typ, n, -1, inline)
            for otag, ctag in _OFFSET_TAGS.items():
                if otag in values and ctag in values:
                    offs = _tag_ints(fh, bo, values[otag], size)
                    cnts = _tag_ints(fh, bo, values[ctag], size)
                    if offs is not None and cnts is not None and offs.size == cnts.size:
                        if offs.size:
                            need = max(need, int((offs + cnts).max()))
            n_ifd += 1
            nxt = raw[count * entry:]
            ifd = struct.unpack(bo + ("Q" if big else "I"), nxt)[0]
        return size, need, n_ifd


def _tag_ints(fh, bo: str, value: tuple[int, int, int, bytes], size: int) -> np.ndarray | None:
    """The integer array of a strip/tile offset or count tag (None if unreadable)."""
    typ, n, off, inline = value
    fmt = _INT_FMT.get(typ)
    if fmt is None or n > 50_000_000:
        return None
    width = struct.calcsize(fmt)
    if off >= 0:
        if off + n * width > size:
            return None
        fh.seek(off)
        inline = fh.read(n * width)
    dt = np.dtype(bo + fmt)
    return np.frombuffer(inline[: n * width], dtype=dt).astype(np.uint64)


# ---------------------------------------------------------------------------------------------
# Metadata
# ---------------------------------------------------------------------------------------------


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _positive(text: str | None, what: str, name: str) -> float | None:
    if text is None:
        return None
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise StackError(f"{name}: {what}={_one_line(repr(text))} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise StackError(f"{name}: {what}={v!r} must be a finite number > 0")
    return v


def _ome_metadata(xml: str, name: str) -> tuple[float | None, float | None, int | None]:
    """Pixel size (µm), frame interval (s) and declared plane count from OME-XML."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise StackError(f"{name}: unreadable OME-XML metadata ({_one_line(str(exc))})") from None
    pixels = next((el for el in root.iter() if _local(el.tag) == "Pixels"), None)
    if pixels is None:
        return None, None, None
    pixel_um = frame_s = None
    size = _positive(pixels.get("PhysicalSizeX"), "OME PhysicalSizeX", name)
    unit = pixels.get("PhysicalSizeXUnit", "µm")
    if size is not None and unit in _LENGTH_TO_UM:
        pixel_um = size * _LENGTH_TO_UM[unit]
    inc = pixels.get("TimeIncrement")
    tunit = pixels.get("TimeIncrementUnit", "s")
    inc_v = _positive(inc, "OME TimeIncrement", name) if inc not in (None, "0", "0.0") else None
    if inc_v is not None and tunit in _TIME_TO_S:
        frame_s = inc_v * _TIME_TO_S[tunit]
    else:  # fall back to the plane time stamps
        stamps = []
        for el in pixels:
            delta = el.get("DeltaT")
            if _local(el.tag) == "Plane" and delta is not None:
                u = el.get("DeltaTUnit", "s")
                if u in _TIME_TO_S and el.get("TheC", "0") == "0" and el.get("TheZ", "0") == "0":
                    try:
                        t = float(delta)
                    except ValueError:
                        continue
                    if math.isfinite(t):
                        stamps.append(t * _TIME_TO_S[u])
        if len(stamps) >= 2:
            dt = float(np.median(np.diff(sorted(stamps))))
            frame_s = dt if math.isfinite(dt) and dt > 0 else None
    planes = 1
    for key in ("SizeT", "SizeC", "SizeZ"):
        try:
            planes *= max(1, int(pixels.get(key, "1")))
        except ValueError:
            return pixel_um, frame_s, None
    return pixel_um, frame_s, planes


def check_calibration(pixel_um: float | None, frame_s: float | None, name: str) -> None:
    """Refuse a non-finite or non-positive pixel size or frame interval (StackError)."""
    for what, v, unit in (("pixel size", pixel_um, "µm"), ("frame interval", frame_s, "s")):
        if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise StackError(f"{name}: {what} {v!r} {unit} must be a finite number > 0")


# ---------------------------------------------------------------------------------------------
# Pixels
# ---------------------------------------------------------------------------------------------


def finite_frames(stack: np.ndarray) -> np.ndarray:
    """Boolean per frame of ``(T, rows, cols)``: True where every pixel is finite (always
    True for integer stacks)."""
    if stack.ndim == 2:
        stack = stack[np.newaxis]
    if stack.dtype.kind != "f":
        return np.ones(stack.shape[0], dtype=bool)
    out = np.empty(stack.shape[0], dtype=bool)
    for i in range(stack.shape[0]):  # frame by frame: no full-size temporary
        out[i] = bool(np.isfinite(stack[i]).all())
    return out


def _memory_limit_bytes() -> int:
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2)
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 8 << 30


class _LogCapture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def read_stack(path: str | Path) -> StackFile:
    """Read a single-channel time series ``(T, rows, cols)`` from a TIFF/OME-TIFF file.

    Pixel size and frame interval come from OME-XML (``PhysicalSizeX``, ``TimeIncrement`` or
    plane ``DeltaT``) or ImageJ metadata (``finterval``, resolution in microns) when present.

    Raises:
        StackError: (one line naming the file) truncated, not a TIFF, corrupt, too large, more
            than one non-singleton axis besides T, Y, X, an unsupported pixel type, invalid
            calibration metadata, or no finite frame at all.
    """
    import tifffile

    path = Path(path)
    name = _one_line(str(path))
    try:
        st = path.stat()
    except OSError as exc:
        raise StackError(f"cannot read {name}: {_one_line(exc.strerror or str(exc))}") from None
    if not stat.S_ISREG(st.st_mode):
        raise StackError(f"{name} is not a regular file")
    if st.st_size == 0:
        raise StackError(f"{name} is empty (0 bytes)")
    try:
        size, need, n_ifd = tiff_structure_end(path)
    except OSError as exc:
        raise StackError(f"cannot read {name}: {_one_line(str(exc))}") from None
    except struct.error:
        raise StackError(f"{name}: corrupt TIFF structure") from None
    if need > size:
        raise StackError(
            f"{name} is truncated: it ends at {size} bytes but its TIFF structure refers to "
            f"data up to byte {need} (an incomplete copy or an interrupted recording?)"
        )
    capture = _LogCapture()
    logger = logging.getLogger("tifffile")
    logger.addHandler(capture)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data, axes, shape, pixel_um, frame_s = _read_tiff(tifffile, path, name, st)
    except StackError:
        raise
    except MemoryError:
        raise StackError(f"{name}: not enough memory to load the stack") from None
    except Exception as exc:  # tifffile raises many types for damaged input
        raise StackError(f"cannot read {name} as a TIFF stack: "
                         f"{_one_line(str(exc)) or type(exc).__name__}") from None
    finally:
        logger.removeHandler(capture)
    if any("offset" in m or "failed to read" in m or "truncat" in m for m in capture.messages):
        raise StackError(f"{name} is truncated or corrupt: {_one_line(capture.messages[0])}")
    check_calibration(pixel_um, frame_s, name)
    keep = [i for i, a in enumerate(axes) if a in "YX" or data.shape[i] > 1]
    data = data.reshape([data.shape[i] for i in keep])
    kept_axes = "".join(axes[i] for i in keep)
    if data.ndim == 2:
        data = data[np.newaxis]
    elif data.ndim != 3:
        raise StackError(
            f"{name}: expected a single-channel time series (T, Y, X), got axes {axes} with "
            f"shape {shape}"
        )
    elif kept_axes[-2:] != "YX":
        raise StackError(f"{name}: expected the last two axes to be Y, X, got {axes}")
    if data.dtype.kind not in "uif":
        raise StackError(f"{name}: unsupported pixel type {data.dtype}")
    if not data.dtype.isnative:
        data = data.astype(data.dtype.newbyteorder("="))
    if data.size == 0:
        raise StackError(f"{name}: the stack has no pixels (shape {data.shape})")
    ok = finite_frames(data)
    if not ok.any():
        raise StackError(
            f"{name}: every frame ({data.shape[0]}) has non-finite pixels (NaN or ±inf); "
            "nothing to track"
        )
    bad = tuple(int(i) for i in np.flatnonzero(~ok))
    return StackFile(data, pixel_um, frame_s, bad)


def _read_tiff(tifffile, path: Path, name: str, st: os.stat_result):
    """(data, axes, shape, pixel_um, frame_s) of the first series."""
    with tifffile.TiffFile(path) as tif:
        if not tif.series:
            raise StackError(f"{name}: the TIFF holds no image series")
        series = tif.series[0]
        nbytes = int(np.prod(series.shape, dtype=np.float64)) * series.dtype.itemsize
        if nbytes > _memory_limit_bytes():
            raise StackError(f"{name}: the stack is {nbytes / 2**30:.3g} GiB, more than half "
                             "the machine's memory")
        offset = getattr(series, "dataoffset", None)
        if offset is not None and offset + nbytes > st.st_size:
            raise StackError(
                f"{name} is truncated: it ends at {st.st_size} bytes but its image data needs "
                f"{offset + nbytes}"
            )
        pixel_um = frame_s = None
        if tif.is_ome and tif.ome_metadata:
            pixel_um, frame_s, planes = _ome_metadata(tif.ome_metadata, name)
            if planes is not None and len(tif.pages) < planes and offset is None:
                raise StackError(
                    f"{name} is truncated: its OME metadata declares {planes} planes but the "
                    f"file holds {len(tif.pages)}"
                )
        elif tif.is_imagej and tif.imagej_metadata:
            ij = tif.imagej_metadata
            if ij.get("finterval"):
                frame_s = _positive(ij["finterval"], "ImageJ finterval", name)
            unit = str(ij.get("unit", "")).replace("\\u00B5", "µ")
            tag = tif.pages[0].tags.get("XResolution")
            if tag is not None and unit in _LENGTH_TO_UM:
                num, den = tag.value
                if num > 0 and den > 0:
                    pixel_um = den / num * _LENGTH_TO_UM[unit]
        data = series.asarray()
        return data, series.axes, series.shape, pixel_um, frame_s
