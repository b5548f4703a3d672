"""Molecule videos as OME-Zarr (Zarr v3, OME-NGFF 0.5), written frame by frame, crash-safe.

Layout of ``mol_NNNNN/video.ome.zarr``::

    zarr.json        the group: OME-NGFF ``multiscales`` (axes t [s], y, x [µm], the scale)
    0/zarr.json      the array: uint16 (T, Y, X), one frame per chunk, blosc-zstd + shuffle
    0/c/T/0/0        one compressed chunk per frame

The writer encodes each chunk with the same Blosc library zarr-python uses and writes it under
a temporary name, then renames it, so a chunk file is either complete or absent; the array's
``shape`` (its frame count) is advanced after the chunks it covers, every
``shape_every`` frames and at the end. A kill therefore leaves every completed chunk on disk and
readable, and the shape never covers a chunk that is not there; :func:`repair_video` extends
the shape over the chunks written after the last advance (the run's resume does that).
Writing the chunks directly costs half the CPU of zarr-python's ``array[i] = frame`` (its
asynchronous store path, ≈ 1.4 ms of a 448×448 frame's 2.8 ms); the files are the same Zarr.

Read it with :func:`open_video` (a ``zarr.Array``), :func:`read_video_frames`, or lazily with
``dask.array.from_zarr(path, component="0")``. Old run folders (``video.ome.tif``) are read by
the same functions.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numcodecs import Blosc

VIDEO_NAME = "video.ome.zarr"
"""The video of a molecule folder."""
LEGACY_VIDEO_NAME = "video.ome.tif"
"""The video of run folders written before OME-Zarr."""
ARRAY = "0"
"""The full-resolution array of the multiscales group."""

CODEC: dict[str, Any] = {"cname": "zstd", "clevel": 1, "shuffle": "shuffle",
                         "blocksize": "frame"}
"""The lossless codec (zarr's blosc codec configuration): zstd level 1 on byte-shuffled 16-bit
pixels, one blosc block per frame (``"frame"``: the chunk's bytes; an int gives a fixed block
size). On the twin's stretched-molecule frames (448×448, noise of a few ADU) byte shuffle lets
zstd entropy-code the low bytes: ≈ 0.21 of the raw size, against ≈ 0.255 with bit shuffle
(which splits each pixel's noise over independent bit planes). With the frame as one block it
costs ≈ 1.5× bit shuffle's encode time instead of ≈ 3× with blosc's small automatic blocks
(benchmarks/bench_video_writer.py, docs/benchmarks.md)."""
_SHUFFLE = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE,
            "bitshuffle": Blosc.BITSHUFFLE}


def ome_attributes(pixel_um: float, frame_s: float, name: str = "video") -> dict[str, Any]:
    """The group's OME-NGFF 0.5 attributes: axes t (s), y, x (µm) and their scale."""
    return {"ome": {"version": "0.5", "multiscales": [{
        "name": name,
        "axes": [{"name": "t", "type": "time", "unit": "second"},
                 {"name": "y", "type": "space", "unit": "micrometer"},
                 {"name": "x", "type": "space", "unit": "micrometer"}],
        "datasets": [{"path": ARRAY, "coordinateTransformations": [
            {"type": "scale", "scale": [float(frame_s), float(pixel_um), float(pixel_um)]}]}],
    }]}}


def _json_atomic(path: Path, obj: Any, sync: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(json.dumps(obj, indent=2))
        if sync:
            fh.flush()
            os.fsync(fh.fileno())
    tmp.replace(path)


def _blocksize(shape_yx: tuple[int, int], codec: dict[str, Any]) -> int:
    """The blosc block size in bytes (``"frame"``: one block per 16-bit frame)."""
    size = codec.get("blocksize", "frame")
    return 2 * int(shape_yx[0]) * int(shape_yx[1]) if size == "frame" else int(size)


def _array_metadata(shape_yx: tuple[int, int], codec: dict[str, Any]) -> dict[str, Any]:
    """The array's zarr.json (Zarr v3), with zero frames."""
    h, w = (int(v) for v in shape_yx)
    return {
        "shape": [0, h, w],
        "data_type": "uint16",
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [1, h, w]}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": 0,
        "codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                   {"name": "blosc", "configuration": {
                       "typesize": 2, "cname": codec["cname"], "clevel": int(codec["clevel"]),
                       "shuffle": codec["shuffle"],
                       "blocksize": _blocksize((h, w), codec)}}],
        "attributes": {},
        "zarr_format": 3,
        "node_type": "array",
        "storage_transformers": [],
        "dimension_names": ["t", "y", "x"],
    }


class ZarrVideoWriter:
    """A (T, Y, X) uint16 OME-Zarr video written one frame (one chunk) at a time.

    Args:
        path: the ``….ome.zarr`` folder (created; an existing one is replaced).
        shape_yx: the frame shape.
        pixel_um, frame_s: the scale of y, x (µm) and t (s).
        shape_every: the array's shape is advanced after this many new frames (and at
            :meth:`close`); the chunks after the last advance are recovered by
            :func:`repair_video`.
        codec: zarr blosc configuration (``cname``, ``clevel``, ``shuffle``).
    """

    def __init__(self, path: str | Path, shape_yx: tuple[int, int], pixel_um: float,
                 frame_s: float, shape_every: int = 32,
                 codec: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.shape_yx = (int(shape_yx[0]), int(shape_yx[1]))
        self.codec = dict(CODEC if codec is None else codec)
        self.shape_every = max(1, int(shape_every))
        if self.path.exists():
            shutil.rmtree(self.path)
        (self.path / ARRAY / "c").mkdir(parents=True)
        _json_atomic(self.path / "zarr.json",
                     {"zarr_format": 3, "node_type": "group",
                      "attributes": ome_attributes(pixel_um, frame_s)}, sync=False)
        self._meta = _array_metadata(self.shape_yx, self.codec)
        self._write_shape(0, sync=False)
        self._blosc = Blosc(cname=self.codec["cname"], clevel=int(self.codec["clevel"]),
                            shuffle=_SHUFFLE[self.codec["shuffle"]],
                            blocksize=_blocksize(self.shape_yx, self.codec))
        self.n_frames = 0
        self._shape_frames = 0
        self.bytes_written = 0

    def _write_shape(self, n: int, sync: bool) -> None:
        self._meta["shape"][0] = int(n)
        _json_atomic(self.path / ARRAY / "zarr.json", self._meta, sync=sync)
        self._shape_frames = int(n)

    def add(self, frame: np.ndarray) -> None:
        """Encode and write one frame (uint16, ``shape_yx``) as the next chunk."""
        if frame.shape != self.shape_yx:
            raise ValueError(f"frame shape {frame.shape} differs from the video's "
                             f"{self.shape_yx}")
        data = self._blosc.encode(np.ascontiguousarray(frame, dtype="<u2"))
        folder = self.path / ARRAY / "c" / str(self.n_frames) / "0"
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / "0.tmp"
        with open(tmp, "wb") as fh:
            fh.write(data)
        tmp.replace(folder / "0")
        self.bytes_written += len(data)
        self.n_frames += 1
        if self.n_frames - self._shape_frames >= self.shape_every:
            self._write_shape(self.n_frames, sync=False)

    def close(self) -> None:
        """Advance the shape over every written frame (fsync'd)."""
        self._write_shape(self.n_frames, sync=True)


def write_zarr_video(path: str | Path, frames: Sequence[np.ndarray] | np.ndarray,
                     pixel_um: float, frame_s: float) -> int:
    """Write a whole stack (T, Y, X) as an OME-Zarr video; returns the number of frames."""
    frames = np.asarray(frames)
    w = ZarrVideoWriter(path, frames.shape[1:], pixel_um, frame_s)
    for f in frames:
        w.add(f)
    w.close()
    return w.n_frames


def _chunk_ok(path: Path, blosc: Blosc, nbytes: int) -> bool:
    try:
        return len(blosc.decode(path.read_bytes())) == nbytes
    except Exception:  # noqa: BLE001 - any damage means "not a complete chunk"
        return False


def repair_video(path: str | Path) -> int:
    """Make the shape cover every complete chunk written (a video cut by a kill).

    Removes half-written ``*.tmp`` chunks, counts the consecutive decodable chunks from the
    first and writes that frame count into the array's metadata (atomically). Returns it."""
    arr = Path(path) / ARRAY
    meta = json.loads((arr / "zarr.json").read_text(encoding="utf-8"))
    for tmp in (arr / "c").rglob("*.tmp"):
        tmp.unlink()
    h, w = meta["shape"][1:]
    cfg = next(c["configuration"] for c in meta["codecs"] if c["name"] == "blosc")
    blosc = Blosc(cname=cfg["cname"], clevel=cfg["clevel"], shuffle=_SHUFFLE[cfg["shuffle"]])
    n = int(meta["shape"][0])
    while (arr / "c" / str(n) / "0" / "0").exists() and _chunk_ok(
            arr / "c" / str(n) / "0" / "0", blosc, 2 * h * w):
        n += 1
    if n != meta["shape"][0]:
        meta["shape"][0] = n
        _json_atomic(arr / "zarr.json", meta, sync=True)
    return n


# ---------------------------------------------------------------------------- reading
def video_path(folder: str | Path) -> Path | None:
    """The video of a molecule folder (OME-Zarr, else a legacy OME-TIFF), or None."""
    folder = Path(folder)
    for name in (VIDEO_NAME, LEGACY_VIDEO_NAME):
        if (folder / name).exists():
            return folder / name
    return None


def open_video(path: str | Path) -> Any:
    """A video's frames as an array-like (T, Y, X): a ``zarr.Array`` for OME-Zarr, a
    memory-mapped or loaded ``numpy`` array for an OME-TIFF."""
    path = Path(path)
    if path.name.endswith(".zarr"):
        import zarr

        return zarr.open_array(path / ARRAY, mode="r")
    import tifffile

    return tifffile.imread(path)


def read_video(path: str | Path) -> np.ndarray:
    """All frames of a video as one (T, Y, X) uint16 array. An OME-Zarr video in the layout
    :class:`ZarrVideoWriter` writes (one blosc chunk per frame, little-endian) is decoded
    chunk by chunk with Blosc directly — the same bytes zarr-python reads, in ≈ half its time
    (no asynchronous store); any other Zarr array, or an OME-TIFF, through :func:`open_video`."""
    path = Path(path)
    if path.name.endswith(".zarr"):
        meta = json.loads((path / ARRAY / "zarr.json").read_text(encoding="utf-8"))
        n, h, w = (int(v) for v in meta["shape"])
        names = [c["name"] for c in meta["codecs"]]
        if (meta["chunk_grid"]["configuration"]["chunk_shape"] == [1, h, w]
                and names == ["bytes", "blosc"] and meta["data_type"] == "uint16"
                and meta["codecs"][0]["configuration"].get("endian") == "little"
                and meta["chunk_key_encoding"]["configuration"].get("separator") == "/"):
            blosc = Blosc()
            out = np.empty((n, h, w), np.uint16)
            for k in range(n):
                chunk = path / ARRAY / "c" / str(k) / "0" / "0"
                if chunk.exists():
                    out[k] = np.frombuffer(blosc.decode(chunk.read_bytes()),
                                           "<u2").reshape(h, w)
                else:  # a missing chunk reads as the fill value, as in zarr
                    out[k] = int(meta.get("fill_value", 0))
            return out
    video = np.asarray(open_video(path)[:])
    return video[None] if video.ndim == 2 else video


def video_scale(path: str | Path) -> dict[str, float]:
    """``{"t_s": frame time, "y_um": pixel, "x_um": pixel}`` of an OME-Zarr video."""
    attrs = json.loads((Path(path) / "zarr.json").read_text(encoding="utf-8"))["attributes"]
    ms = attrs["ome"]["multiscales"][0]
    scale = next(t["scale"] for t in ms["datasets"][0]["coordinateTransformations"]
                 if t["type"] == "scale")
    return {"t_s": float(scale[0]), "y_um": float(scale[1]), "x_um": float(scale[2])}


def read_video_frames(path: str | Path, indices: Sequence[int]) -> list[np.ndarray]:
    """Frames by index (uint16 images); IndexError for one outside the video."""
    path = Path(path)
    if path.name.endswith(".zarr"):
        arr = open_video(path)
        n = int(arr.shape[0])
        out = []
        for k in indices:
            if not 0 <= k < n:
                raise IndexError(f"{path}: frame {k} out of range (0..{n - 1})")
            out.append(np.asarray(arr[int(k)]))
        return out
    import tifffile

    with tifffile.TiffFile(path) as tif:
        n = len(tif.pages)
        out = []
        for k in indices:
            if not 0 <= k < n:
                raise IndexError(f"{path}: frame {k} out of range (0..{n - 1})")
            out.append(np.asarray(tif.pages[k].asarray()))
        return out


def video_frame_count(path: str | Path) -> int:
    """The number of frames of a video."""
    path = Path(path)
    if path.name.endswith(".zarr"):
        meta = json.loads((path / ARRAY / "zarr.json").read_text(encoding="utf-8"))
        return int(meta["shape"][0])
    import tifffile

    with tifffile.TiffFile(path) as tif:
        return len(tif.pages)


class VideoReader:
    """An open video (OME-Zarr or legacy OME-TIFF): ``len()``, :meth:`frame`, :meth:`close`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._tif: Any = None
        if self.path.name.endswith(".zarr"):
            self._arr: Any = open_video(self.path)
            self._n = int(self._arr.shape[0])
        else:
            import tifffile

            self._tif = tifffile.TiffFile(self.path)
            self._n = len(self._tif.pages)

    def __len__(self) -> int:
        return self._n

    def frame(self, k: int) -> np.ndarray:
        """Frame ``k`` (uint16 image)."""
        if not 0 <= k < self._n:
            raise IndexError(f"{self.path}: frame {k} out of range (0..{self._n - 1})")
        if self._tif is not None:
            return np.asarray(self._tif.pages[k].asarray())
        return np.asarray(self._arr[int(k)])

    def close(self) -> None:
        """Release the file (an OME-TIFF's handle)."""
        if self._tif is not None:
            self._tif.close()
