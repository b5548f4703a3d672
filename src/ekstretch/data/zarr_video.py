"""Molecule videos as OME-Zarr (Zarr v3, OME-NGFF 0.5), written frame by frame, crash-safe.

Layout of ``mol_NNNNN/video.ome.zarr``::

    zarr.json        the group: OME-NGFF ``multiscales`` (axes t [s], y, x [µm], the scale)
    0/zarr.json      the array: uint16 (T, Y, X), one frame per chunk, sharded: a shard of
                     ``frames_per_shard`` frames per file, each chunk blosc (zstd + shuffle)
    0/c/K/0/0        shard K: its chunks one after another, then the shard index (offset and
                     size of each chunk, crc32c), as Zarr v3's ``sharding_indexed`` codec reads

Each frame is encoded as it arrives (:func:`encode_frame`: its bytes split into the low-byte and
the high-byte plane — blosc's byte shuffle —, the planes compressed as one zstd frame with
zstd's fast strategy and a 256-entry hash table, wrapped in a blosc chunk header) and appended
to its shard's ``….partial`` file with one write. When a shard is full (and at the end) its
index is appended and the file renamed to its final name; only then is the array's ``shape``
advanced over it. A kill therefore leaves every completed shard readable, the shape never
covers a chunk that is not there, and the chunks of the shard being written stay in its
``.partial`` file: :func:`repair_video` finishes it (a blosc chunk header gives the chunk's
length, so the complete chunks are found by reading the file from the start) and extends the
shape over them (the run's resume does that).

Why this encoder: a 448×448 frame of the twin (background ≈ 104 ADU with a few ADU of noise)
holds ≈ 3.25 bits per pixel of entropy, all in the low bytes. zstd at level 1 codes the shuffled
frame to 0.209 of its size (Huffman-coded low bytes, the high bytes matched away), but its
16 k-entry hash table mostly finds spurious matches in the noise; with 256 entries the same
zstd frame costs ≈ half the CPU (0.209 of the size too), and one write into an open shard
replaces a file created and renamed per frame (docs/benchmarks.md). The chunks are ordinary
blosc chunks: zarr-python, dask and napari decode them with the blosc codec every Zarr reader
has, as :func:`read_video` does.

Read it with :func:`open_video` (a ``zarr.Array``), :func:`read_video_frames`, or lazily with
``dask.array.from_zarr(path, component="0")``. Old run folders (``video.ome.tif``, or OME-Zarr
with a file per frame) are read by the same functions.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import google_crc32c
import numpy as np
import zstandard
from numba import njit
from numcodecs import Blosc

VIDEO_NAME = "video.ome.zarr"
"""The video of a molecule folder."""
LEGACY_VIDEO_NAME = "video.ome.tif"
"""The video of run folders written before OME-Zarr."""
ARRAY = "0"
"""The full-resolution array of the multiscales group."""
FRAMES_PER_SHARD = 32
"""Frames per shard file (and per advance of the array's shape)."""

CODEC: dict[str, Any] = {"cname": "zstd", "clevel": 1, "shuffle": "shuffle",
                         "blocksize": "frame", "encoder": "zstd-fast"}
"""The lossless codec: zarr's blosc codec configuration (zstd on byte-shuffled 16-bit pixels,
one blosc block per frame: ``"frame"``; an int gives a fixed block size) and the encoder:
``"zstd-fast"`` (:func:`encode_frame`: the shuffled frame as one zstd frame with
:data:`ZSTD_PARAMETERS`, in a blosc chunk; for ``zstd`` + ``shuffle`` + ``"frame"`` only) or
``"blosc"`` (c-blosc's own call of zstd at ``clevel``, for any configuration). Both give blosc
chunks that any blosc decoder reads."""
ZSTD_PARAMETERS: dict[str, int] = {"window_log": 17, "hash_log": 8, "chain_log": 12,
                                   "search_log": 1, "min_match": 7, "target_length": 0}
"""zstd's fast strategy (level 1's) with a 256-entry hash table and 7-byte minimum matches:
on noisy frames the same size as level 1 at ≈ half its CPU (``target_length`` 0 keeps the
literals Huffman-coded, which zstd's negative levels do not)."""
_SHUFFLE = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE,
            "bitshuffle": Blosc.BITSHUFFLE}
_NO_CHUNK = 2 ** 64 - 1
"""A shard index entry of a chunk that is not there (Zarr v3 sharding)."""
_BLOSC_ZSTD_SHUFFLE_NOSPLIT = 0x01 | 0x10 | (4 << 5)
"""blosc chunk flags: byte shuffle, one stream per block, zstd (blosc's chunk format 2)."""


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


def _array_metadata(shape_yx: tuple[int, int], codec: dict[str, Any],
                    frames_per_shard: int) -> dict[str, Any]:
    """The array's zarr.json (Zarr v3, sharded), with zero frames."""
    h, w = (int(v) for v in shape_yx)
    return {
        "shape": [0, h, w],
        "data_type": "uint16",
        "chunk_grid": {"name": "regular",
                       "configuration": {"chunk_shape": [int(frames_per_shard), h, w]}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": 0,
        "codecs": [{"name": "sharding_indexed", "configuration": {
            "chunk_shape": [1, h, w],
            "codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                       {"name": "blosc", "configuration": {
                           "typesize": 2, "cname": codec["cname"],
                           "clevel": int(codec["clevel"]), "shuffle": codec["shuffle"],
                           "blocksize": _blocksize((h, w), codec)}}],
            "index_codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                             {"name": "crc32c"}],
            "index_location": "end"}}],
        "attributes": {},
        "zarr_format": 3,
        "node_type": "array",
        "storage_transformers": [],
        "dimension_names": ["t", "y", "x"],
    }


@njit(cache=True, nogil=True)
def _split_bytes(pixels: np.ndarray, planes: np.ndarray) -> None:
    """blosc's byte shuffle of 2-byte pixels: the low bytes, then the high bytes (one pass;
    numpy's cast + shift takes two, ≈ 2× the time)."""
    n = pixels.size
    for i in range(n):
        v = pixels[i]
        planes[i] = v & 0xFF
        planes[n + i] = v >> 8


class FrameEncoder:
    """Encodes 16-bit frames of one shape into blosc chunks (zstd, byte shuffle, one block).

    ``encoder="zstd-fast"`` (:data:`CODEC`): the frame's low and high bytes are split into two
    planes (blosc's byte shuffle of a 2-byte type), compressed as one zstd frame with
    :data:`ZSTD_PARAMETERS` and wrapped in blosc's chunk header (format 2: one block, one
    stream); a frame zstd cannot shrink is stored by c-blosc itself (uncompressed).
    ``encoder="blosc"``: c-blosc encodes with the configuration's ``cname``/``clevel``/
    ``shuffle``/``blocksize``."""

    def __init__(self, shape_yx: tuple[int, int], codec: dict[str, Any]) -> None:
        self.nbytes = 2 * int(shape_yx[0]) * int(shape_yx[1])
        self._blosc = Blosc(cname=codec["cname"], clevel=int(codec["clevel"]),
                            shuffle=_SHUFFLE[codec["shuffle"]],
                            blocksize=_blocksize(shape_yx, codec))
        self._zstd: zstandard.ZstdCompressor | None = None
        if codec.get("encoder", "blosc") == "zstd-fast":
            if (codec["cname"], codec["shuffle"], codec.get("blocksize", "frame")) != (
                    "zstd", "shuffle", "frame"):
                raise ValueError("the zstd-fast encoder writes zstd + shuffle, one block per "
                                 f"frame; not {codec}")
            params = zstandard.ZstdCompressionParameters(
                strategy=zstandard.STRATEGY_FAST, write_checksum=False, **ZSTD_PARAMETERS)
            self._zstd = zstandard.ZstdCompressor(compression_params=params)
            self._planes = np.empty(self.nbytes, np.uint8)

    def encode(self, frame: np.ndarray) -> list[bytes]:
        """The frame's blosc chunk, as pieces to write one after another."""
        frame = np.ascontiguousarray(frame, dtype="<u2")
        if self._zstd is None:
            return [self._blosc.encode(frame)]
        _split_bytes(frame.reshape(-1), self._planes)
        stream = self._zstd.compress(self._planes.data)
        if len(stream) >= self.nbytes:  # incompressible: blosc stores it as it is
            return [self._blosc.encode(frame)]
        # version 2, zstd format 1, flags, typesize 2, nbytes, blocksize, total bytes; the
        # block's start; the stream's size
        head = struct.pack("<4B5i", 2, 1, _BLOSC_ZSTD_SHUFFLE_NOSPLIT, 2, self.nbytes,
                           self.nbytes, 24 + len(stream), 20, len(stream))
        return [head, stream]


def _shard_index(entries: Sequence[tuple[int, int]], frames_per_shard: int) -> bytes:
    """A shard's index (Zarr v3 ``sharding_indexed``: offset and size per chunk, uint64
    little-endian, absent chunks 2⁶⁴ − 1) followed by its crc32c."""
    index = np.full((frames_per_shard, 2), _NO_CHUNK, "<u8")
    if entries:
        index[:len(entries)] = entries
    raw = index.tobytes()
    return raw + struct.pack("<I", google_crc32c.value(raw))


class ZarrVideoWriter:
    """A (T, Y, X) uint16 OME-Zarr video written one frame (one chunk) at a time.

    Args:
        path: the ``….ome.zarr`` folder (created; an existing one is replaced).
        shape_yx: the frame shape.
        pixel_um, frame_s: the scale of y, x (µm) and t (s).
        frames_per_shard: frames per shard file; the array's shape is advanced over each
            completed shard (and at :meth:`close`); the chunks of a shard cut by a kill are
            recovered by :func:`repair_video`.
        codec: the blosc configuration and encoder (:data:`CODEC`).
    """

    def __init__(self, path: str | Path, shape_yx: tuple[int, int], pixel_um: float,
                 frame_s: float, frames_per_shard: int = FRAMES_PER_SHARD,
                 codec: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.shape_yx = (int(shape_yx[0]), int(shape_yx[1]))
        self.codec = dict(CODEC if codec is None else codec)
        self.frames_per_shard = max(1, int(frames_per_shard))
        if self.path.exists():
            shutil.rmtree(self.path)
        (self.path / ARRAY / "c").mkdir(parents=True)
        _json_atomic(self.path / "zarr.json",
                     {"zarr_format": 3, "node_type": "group",
                      "attributes": ome_attributes(pixel_um, frame_s)}, sync=False)
        self._meta = _array_metadata(self.shape_yx, self.codec, self.frames_per_shard)
        self._write_shape(0, sync=False)
        self._encoder = FrameEncoder(self.shape_yx, self.codec)
        self.n_frames = 0
        self.bytes_written = 0
        self._fd = -1
        self._entries: list[tuple[int, int]] = []
        self._offset = 0

    def _write_shape(self, n: int, sync: bool) -> None:
        self._meta["shape"][0] = int(n)
        _json_atomic(self.path / ARRAY / "zarr.json", self._meta, sync=sync)

    def _shard(self, k: int) -> Path:
        return self.path / ARRAY / "c" / str(k) / "0" / "0"

    def add(self, frame: np.ndarray) -> None:
        """Encode one frame (uint16, ``shape_yx``) and append it to its shard as the next
        chunk."""
        if frame.shape != self.shape_yx:
            raise ValueError(f"frame shape {frame.shape} differs from the video's "
                             f"{self.shape_yx}")
        pieces = self._encoder.encode(frame)
        if self._fd < 0:
            shard = self._shard(self.n_frames // self.frames_per_shard)
            shard.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(shard.with_name("0.partial"),
                               os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            self._entries, self._offset = [], 0
        size = sum(len(p) for p in pieces)
        if os.writev(self._fd, pieces) != size:
            raise OSError(f"{self.path}: short write of frame {self.n_frames}")
        self._entries.append((self._offset, size))
        self._offset += size
        self.bytes_written += size
        self.n_frames += 1
        if len(self._entries) == self.frames_per_shard:
            self._finish_shard(sync=False)

    def _finish_shard(self, sync: bool) -> None:
        """Append the open shard's index, give it its final name, advance the shape (its
        metadata fsync'd if ``sync``)."""
        os.write(self._fd, _shard_index(self._entries, self.frames_per_shard))
        os.close(self._fd)
        self._fd = -1
        shard = self._shard((self.n_frames - 1) // self.frames_per_shard)
        shard.with_name("0.partial").replace(shard)
        self._write_shape(self.n_frames, sync=sync)

    def close(self) -> None:
        """Finish the last shard and advance the shape over every written frame (fsync'd)."""
        if self._fd >= 0:
            self._finish_shard(sync=True)
        else:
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


def _complete_chunks(data: bytes, nbytes: int) -> list[tuple[int, int]]:
    """(offset, size) of the consecutive complete blosc chunks from the start of ``data`` (a
    shard's chunks as written, without an index): each chunk's length is in its header, and a
    chunk counts when it decodes to ``nbytes``."""
    blosc, out, pos = Blosc(), [], 0
    while pos + 16 <= len(data):
        size = struct.unpack_from("<i", data, pos + 12)[0]
        if size < 16 or pos + size > len(data):
            break
        try:
            ok = len(blosc.decode(data[pos:pos + size])) == nbytes
        except Exception:  # noqa: BLE001 - any damage means "not a complete chunk"
            ok = False
        if not ok:
            break
        out.append((pos, size))
        pos += size
    return out


def _read_shard_index(path: Path, frames_per_shard: int) -> np.ndarray | None:
    """A finished shard's index (frames_per_shard, 2) or None if the file or its crc is bad."""
    n = 16 * frames_per_shard + 4
    try:
        with open(path, "rb") as fh:
            fh.seek(-n, os.SEEK_END)
            tail = fh.read(n)
    except OSError:
        return None
    if len(tail) != n or struct.unpack("<I", tail[-4:])[0] != google_crc32c.value(tail[:-4]):
        return None
    return np.frombuffer(tail[:-4], "<u8").reshape(frames_per_shard, 2)


def _sharded_layout(meta: dict[str, Any]) -> tuple[int, dict[str, Any]] | None:
    """(frames per shard, blosc configuration) of an array in the layout
    :class:`ZarrVideoWriter` writes, else None."""
    h, w = (int(v) for v in meta["shape"][1:])
    codecs = meta.get("codecs") or []
    if (len(codecs) != 1 or codecs[0]["name"] != "sharding_indexed"
            or meta["data_type"] != "uint16"
            or meta["chunk_key_encoding"]["configuration"].get("separator") != "/"):
        return None
    cfg = codecs[0]["configuration"]
    inner = cfg["codecs"]
    if (cfg["chunk_shape"] != [1, h, w] or cfg.get("index_location", "end") != "end"
            or [c["name"] for c in inner] != ["bytes", "blosc"]
            or inner[0]["configuration"].get("endian") != "little"
            or [c["name"] for c in cfg["index_codecs"]] != ["bytes", "crc32c"]):
        return None
    return int(meta["chunk_grid"]["configuration"]["chunk_shape"][0]), inner[1]["configuration"]


def repair_video(path: str | Path) -> int:
    """Make the video cover every complete chunk written (a video cut by a kill).

    Finishes a shard left as ``….partial`` (its consecutive complete chunks from the start get
    an index; a torn last chunk is dropped), removes stray ``*.tmp`` files, counts the frames
    present from the first and writes that frame count into the array's metadata
    (atomically). Returns it. A video in another layout is left as it is."""
    arr = Path(path) / ARRAY
    meta = json.loads((arr / "zarr.json").read_text(encoding="utf-8"))
    layout = _sharded_layout(meta)
    if layout is None:
        return int(meta["shape"][0])
    per_shard = layout[0]
    h, w = meta["shape"][1:]
    for tmp in (arr / "c").rglob("*.tmp"):
        tmp.unlink()
    for partial in (arr / "c").rglob("0.partial"):
        data = partial.read_bytes()
        entries = _complete_chunks(data, 2 * h * w)[:per_shard]
        end = entries[-1][0] + entries[-1][1] if entries else 0
        tmp = partial.with_name("0.tmp")
        with open(tmp, "wb") as fh:
            fh.write(data[:end])
            fh.write(_shard_index(entries, per_shard))
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(partial.with_name("0"))
        partial.unlink()
    n = 0
    while True:
        index = _read_shard_index(arr / "c" / str(n // per_shard) / "0" / "0", per_shard)
        if index is None:
            break
        present = index[:, 0] != _NO_CHUNK
        k = int(np.argmin(present)) if not present.all() else per_shard
        n += k
        if k < per_shard:
            break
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
    :class:`ZarrVideoWriter` writes (sharded, one blosc chunk per frame, little-endian) is
    decoded shard by shard with Blosc directly — the same bytes zarr-python reads, in ≈ half
    its time (no asynchronous store); any other Zarr array, or an OME-TIFF, through
    :func:`open_video`."""
    path = Path(path)
    if path.name.endswith(".zarr"):
        meta = json.loads((path / ARRAY / "zarr.json").read_text(encoding="utf-8"))
        layout = _sharded_layout(meta)
        if layout is not None:
            per_shard = layout[0]
            n, h, w = (int(v) for v in meta["shape"])
            blosc = Blosc()
            out = np.full((n, h, w), int(meta.get("fill_value", 0)), np.uint16)
            for s in range(0, n, per_shard):  # a missing chunk reads as the fill value
                shard = path / ARRAY / "c" / str(s // per_shard) / "0" / "0"
                index = _read_shard_index(shard, per_shard)
                if index is None:
                    continue
                data = shard.read_bytes()
                for i, (off, size) in enumerate(index[:min(per_shard, n - s)].tolist()):
                    if off != _NO_CHUNK:
                        out[s + i] = np.frombuffer(blosc.decode(data[off:off + size]),
                                                   "<u2").reshape(h, w)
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
