"""The molecule-video writer: OME-Zarr (today) against the raw + OME-TIFF writer it replaced.

    python benchmarks/bench_video_writer.py --source RUN_DIR [--repeats 3] [--molecules N]
        [--encoders] [--json]

RUN_DIR is a stretch run with recorded molecules (e.g. ``ekstretch stretch --duration 2min
--seed 1 --out RUN_DIR``; its videos may be OME-Zarr or OME-TIFF). Every recorded molecule's
frames are loaded into memory once; then, in the same process and interleaved repeat by repeat,
each molecule is written

* ``tiff``: as the writer did before OME-Zarr — each frame appended to a raw ``frames.partial``
  as it arrives, then at the molecule's end streamed into ``video.ome.tif`` and the raw file
  removed;
* ``zarr``: as :class:`ekstretch.data.writer.MoleculeRecording` does now — each frame encoded
  as it arrives (the default codec: byte shuffle + zstd's fast strategy with a 256-entry hash
  table, in a blosc chunk, :class:`ekstretch.data.zarr_video.FrameEncoder`) and appended to its
  shard of 32 frames (one write per frame; the shard's index and rename once per 32);
* ``zarr_file_per_frame``: the same chunks, one shard (file, created and renamed) per frame —
  the cost of the file layout the writer had before sharding;
* ``zarr_blosc_zstd1``: c-blosc's own zstd level 1 + byte shuffle (the default codec until
  2026-12-24), sharded; ``…_file_per_frame``: the writer as it was before (≈);
* ``zarr_bitshuffle``, ``zarr_lz4_bitshuffle``: zstd-1 / lz4 on bit-shuffled 256 KiB blocks
  (faster encoders, larger files).

With ``--encoders`` it also times the encode alone (no file) of other lossless codecs on the
same frames, each frame once per repeat, interleaved: zstd at other levels and through
``zstandard``, lz4/lz4hc, blosc2 (its codecs and filters), ``imagecodecs`` (FITS Rice, JPEG-LS,
JPEG XL effort 1, HTJ2K, JPEG 2000, LERC, PNG), pcodec — each only if its package is installed
(they are not dependencies of ekstretch: ``pip install blosc2 imagecodecs pcodec``); the
image codecs that cost milliseconds per frame on the first 40 frames only.

``--molecules N`` takes the first N recorded molecules only (memory: all frames are held).

Every writer first writes 40 frames untimed (imports, numba's compiled-code cache), and each
repeat's files are removed after they are measured (untimed). Reported:
CPU per frame (``time.process_time``: user + system of this process, so blosc's
threads and the kernel's write work count) and wall per frame, the median over repeats, the
ratio zarr/tiff (of the medians, and the median of the per-repeat ratios: "paired"), the disk
per molecule (bytes of its files) and per *stretched* molecule
(outcome ``stretched`` in molecules.parquet), and the read-back check (bit-identical).
Targets: disk per stretched molecule ≤ 8 MB, CPU per frame ≤ 1.05 × the TIFF writer's.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.data.video import write_ome_tiff
from ekstretch.data.zarr_video import (
    FRAMES_PER_SHARD,
    ZarrVideoWriter,
    open_video,
    read_video,
    read_video_frames,
    video_frame_count,
    video_path,
)


def _tiff_writer(folder: Path, frames: np.ndarray, pixel_um: float, frame_s: float) -> None:
    """The previous writer's video path (raw partial file, OME-TIFF at the end)."""
    folder.mkdir(parents=True, exist_ok=True)
    raw_path = folder / "frames.partial"
    n, h, w = frames.shape
    with open(raw_path, "wb") as raw:
        for f in frames:
            raw.write(np.ascontiguousarray(f).tobytes())
    mm = np.memmap(raw_path, dtype=np.uint16, mode="r", shape=(n, h, w))
    write_ome_tiff(folder / "video.ome.tif", (mm[i] for i in range(n)), n, (h, w), pixel_um,
                   frame_s)
    del mm
    raw_path.unlink()


def _zarr_writer(folder: Path, frames: np.ndarray, pixel_um: float, frame_s: float,
                 codec: dict | None = None, frames_per_shard: int = FRAMES_PER_SHARD) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    w = ZarrVideoWriter(folder / "video.ome.zarr", frames.shape[1:], pixel_um, frame_s,
                        frames_per_shard=frames_per_shard, codec=codec)
    for f in frames:
        w.add(f)
    w.close()


def _disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() \
        else path.stat().st_size


_BLOSC_ZSTD1 = {"cname": "zstd", "clevel": 1, "shuffle": "shuffle", "blocksize": "frame",
                "encoder": "blosc"}
_BITSHUFFLE = {"cname": "zstd", "clevel": 1, "shuffle": "bitshuffle", "blocksize": 1 << 18,
               "encoder": "blosc"}
_LZ4_BITSHUFFLE = {"cname": "lz4", "clevel": 5, "shuffle": "bitshuffle", "blocksize": 1 << 18,
                   "encoder": "blosc"}
WRITERS = {
    "tiff": _tiff_writer,
    "zarr": _zarr_writer,
    "zarr_file_per_frame": lambda folder, frames, px, dt: _zarr_writer(
        folder, frames, px, dt, frames_per_shard=1),
    "zarr_blosc_zstd1": lambda folder, frames, px, dt: _zarr_writer(
        folder, frames, px, dt, _BLOSC_ZSTD1),
    "zarr_blosc_zstd1_file_per_frame": lambda folder, frames, px, dt: _zarr_writer(
        folder, frames, px, dt, _BLOSC_ZSTD1, frames_per_shard=1),
    "zarr_bitshuffle": lambda folder, frames, px, dt: _zarr_writer(
        folder, frames, px, dt, _BITSHUFFLE),
    "zarr_lz4_bitshuffle": lambda folder, frames, px, dt: _zarr_writer(
        folder, frames, px, dt, _LZ4_BITSHUFFLE),
}


def _encoders(shape_yx: tuple[int, int]) -> dict[str, tuple[Any, Any]]:
    """name → (encode, decode) of the lossless encoders the installed packages offer."""
    from numcodecs import Blosc

    from ekstretch.data.zarr_video import CODEC, FrameEncoder

    nbytes = 2 * shape_yx[0] * shape_yx[1]
    out: dict[str, tuple[Any, Any]] = {}

    def u16(b: Any) -> np.ndarray:
        return np.frombuffer(bytes(b), "<u2")

    fe = FrameEncoder(shape_yx, CODEC)
    out["default: zstd-fast + shuffle (FrameEncoder)"] = (
        lambda f: b"".join(fe.encode(f)), lambda d: u16(Blosc().decode(d)))
    blosc_cfgs = [("zstd", lv, Blosc.SHUFFLE, nbytes) for lv in (1, 2, 3)] + [
        ("zstd", 1, Blosc.BITSHUFFLE, 1 << 18), ("zstd", 1, Blosc.SHUFFLE, 0),
        ("lz4", 5, Blosc.SHUFFLE, nbytes), ("lz4", 5, Blosc.BITSHUFFLE, 1 << 18),
        ("lz4hc", 9, Blosc.SHUFFLE, nbytes), ("zlib", 1, Blosc.SHUFFLE, nbytes)]
    for cname, lv, sh, bs in blosc_cfgs:
        b = Blosc(cname=cname, clevel=lv, shuffle=sh, blocksize=bs)
        name = (f"blosc {cname}-{lv} + {['no', 'byte', 'bit'][sh]}shuffle, "
                f"{'frame' if bs == nbytes else 'auto' if bs == 0 else bs // 1024} blocks")
        out[name] = (b.encode, lambda d: u16(Blosc().decode(d)))
    try:
        import zstandard
        from numcodecs import Shuffle
    except ImportError:
        pass
    else:
        shf = Shuffle(elementsize=2)
        dz = zstandard.ZstdDecompressor()
        for lv in (-5, -1, 1, 3):
            z = zstandard.ZstdCompressor(level=lv)
            out[f"numcodecs.shuffle + zstd level {lv} (zarr v3 zstd codec)"] = (
                functools.partial(lambda z, f: z.compress(shf.encode(f)), z),
                lambda d: u16(shf.decode(dz.decompress(d))))
    try:
        import blosc2
    except ImportError:
        pass
    else:
        blosc2.set_nthreads(1)
        S, BS, BD = blosc2.Filter.SHUFFLE, blosc2.Filter.BITSHUFFLE, blosc2.Filter.BYTEDELTA
        for name, codec, lv, filters in (
                ("zstd-1 + shuffle", blosc2.Codec.ZSTD, 1, [S]),
                ("zstd-1 + shuffle + bytedelta", blosc2.Codec.ZSTD, 1, [S, BD]),
                ("zstd-1 + bitshuffle", blosc2.Codec.ZSTD, 1, [BS]),
                ("lz4 + shuffle", blosc2.Codec.LZ4, 5, [S]),
                ("lz4 + bitshuffle", blosc2.Codec.LZ4, 5, [BS])):
            cp = {"codec": codec, "clevel": lv, "typesize": 2, "filters": filters,
                  "nthreads": 1, "blocksize": nbytes}
            out[f"blosc2 {name}, frame blocks"] = (
                functools.partial(lambda cp, f: blosc2.compress2(f, **cp), cp),
                lambda d: u16(blosc2.decompress2(d)))
    try:
        import imagecodecs as ic
    except ImportError:
        pass
    else:
        h, w = shape_yx
        out["imagecodecs rcomp (FITS Rice)"] = (
            ic.rcomp_encode, lambda d: ic.rcomp_decode(d, shape=(h, w), dtype=np.uint16))
        out["imagecodecs AEC (CCSDS Rice, preprocessed, 64-sample blocks)"] = (
            lambda f: ic.aec_encode(f, bitspersample=16, flags=ic.AEC.FLAG.DATA_PREPROCESS,
                                    blocksize=64, rsi=128),
            lambda d: np.frombuffer(ic.aec_decode(d, bitspersample=16, blocksize=64, rsi=128,
                                                  flags=ic.AEC.FLAG.DATA_PREPROCESS), "<u2"))
        out["imagecodecs lerc, 0 error"] = (lambda f: ic.lerc_encode(f, level=0.0),
                                            ic.lerc_decode)
        out["imagecodecs deflate-1 + shuffle"] = (
            lambda f: ic.deflate_encode(f.view(np.uint8).reshape(-1, 2).T.copy(), level=1),
            lambda d: np.frombuffer(ic.deflate_decode(d), np.uint8).reshape(2, -1).T.copy()
            .view("<u2"))
        out["imagecodecs JPEG-LS (CharLS) *"] = (ic.jpegls_encode, ic.jpegls_decode)
        out["imagecodecs JPEG XL lossless, effort 1 *"] = (
            lambda f: ic.jpegxl_encode(f, lossless=True, effort=1, numthreads=1),
            ic.jpegxl_decode)
        out["imagecodecs HTJ2K lossless *"] = (lambda f: ic.htj2k_encode(f, level=0),
                                               ic.htj2k_decode)
        out["imagecodecs JPEG 2000 lossless *"] = (
            lambda f: ic.jpeg2k_encode(f, level=0, numthreads=1), ic.jpeg2k_decode)
        out["imagecodecs PNG level 1 *"] = (lambda f: ic.png_encode(f, level=1),
                                            ic.png_decode)
    try:
        import pcodec
        from pcodec import standalone
    except ImportError:
        pass
    else:
        out["pcodec (default config)"] = (
            lambda f: standalone.simple_compress(f.ravel(), pcodec.ChunkConfig()),
            standalone.simple_decompress)
    return out


def encoder_survey(frames: np.ndarray, repeats: int) -> dict[str, dict[str, Any]]:
    """Encode-only CPU per frame (median over repeats, interleaved) and size ratio of every
    installed encoder on ``frames``; those marked ``*`` on the first 40 frames only. Each
    encoder's output is decoded and compared with its frame (``bit_identical``)."""
    enc = _encoders(tuple(frames.shape[1:]))
    cpu: dict[str, list[float]] = {k: [] for k in enc}
    res: dict[str, dict[str, Any]] = {}
    for rep in range(repeats):
        for name, (encode, decode) in enc.items():
            sel = frames[:40] if name.endswith("*") else frames
            c0 = time.process_time()
            out = [encode(f) for f in sel]
            cpu[name].append((time.process_time() - c0) / len(sel))
            if rep == 0:
                res[name] = {
                    "frames": len(sel),
                    "ratio": sum(len(o) for o in out) / sel.nbytes,
                    "bit_identical": all(
                        np.array_equal(np.asarray(decode(o)).reshape(f.shape), f)
                        for o, f in zip(out, sel, strict=True))}
    for name in enc:
        res[name]["cpu_us_per_frame"] = 1e6 * statistics.median(cpu[name])
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", required=True, type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--molecules", type=int, default=None)
    ap.add_argument("--encoders", action="store_true",
                    help="also time the encode alone of other lossless codecs")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    src = args.source
    run = json.loads((src / "run.json").read_text())
    cal = run.get("calibration") or {}
    pixel_um = float(cal.get("pixel_um") or run["settings"]["device"]["optics"]["pixel_um"])
    frame_s = float(run["settings"]["timing"]["frame_s"])
    mols = pd.read_parquet(src / "molecules.parquet")
    videos: dict[int, np.ndarray] = {}
    for mid in mols["molecule_id"]:
        if args.molecules is not None and len(videos) >= args.molecules:
            break
        vp = video_path(src / "molecules" / f"mol_{int(mid):05d}")
        if vp is not None and video_frame_count(vp) > 0:
            videos[int(mid)] = np.asarray(open_video(vp)[:], dtype=np.uint16)
    if not videos:
        raise SystemExit(f"{src} holds no recorded molecule video")
    stretched = {int(m) for m, o in zip(mols["molecule_id"], mols["outcome"], strict=True)
                 if o == "stretched"} & set(videos)
    n_frames = sum(len(v) for v in videos.values())
    cpu: dict[str, list[float]] = {k: [] for k in WRITERS}
    wall: dict[str, list[float]] = {k: [] for k in WRITERS}
    disk: dict[str, dict[int, int]] = {k: {} for k in WRITERS}
    identical = True
    with tempfile.TemporaryDirectory(prefix="bench_video_") as tmp:
        first = next(iter(videos.values()))
        for name, writer in WRITERS.items():  # warm-up, not timed (imports, numba's cache)
            writer(Path(tmp) / f"warmup_{name}", first[:40], pixel_um, frame_s)
        for rep in range(args.repeats):
            for name, writer in WRITERS.items():
                root = Path(tmp) / f"{name}_{rep}"
                c0, w0 = time.process_time(), time.perf_counter()
                for mid, frames in videos.items():
                    writer(root / f"mol_{mid:05d}", frames, pixel_um, frame_s)
                cpu[name].append((time.process_time() - c0) / n_frames)
                wall[name].append((time.perf_counter() - w0) / n_frames)
                for mid in videos:
                    folder = root / f"mol_{mid:05d}"
                    vp = video_path(folder)
                    disk[name][mid] = _disk_bytes(vp)
                    if rep == 0:
                        back = np.stack(read_video_frames(vp, range(len(videos[mid]))))
                        identical &= bool(np.array_equal(back, videos[mid]))
                        identical &= bool(np.array_equal(read_video(vp), videos[mid]))
                # every repeat starts from the same page cache: a repeat's ≈ 0.5 GB of TIFFs
                # left on disk pushes the next ones past the kernel's dirty-page threshold,
                # where the TIFF writer's CPU triples
                shutil.rmtree(root)
    res: dict = {"source": str(src), "molecules": len(videos), "stretched": len(stretched),
                 "frames": n_frames, "frame_shape": list(next(iter(videos.values())).shape[1:]),
                 "frames_per_stretched_molecule": (
                     statistics.mean(len(videos[m]) for m in stretched) if stretched else None),
                 "repeats": args.repeats, "bit_identical": identical, "writers": {}}
    for name in WRITERS:
        per_str = [disk[name][m] for m in stretched] or list(disk[name].values())
        res["writers"][name] = {
            "cpu_us_per_frame": 1e6 * statistics.median(cpu[name]),
            "wall_us_per_frame": 1e6 * statistics.median(wall[name]),
            "cpu_us_per_frame_all": [1e6 * c for c in cpu[name]],
            "mb_per_molecule": statistics.mean(disk[name].values()) / 1e6,
            "mb_per_stretched_molecule": statistics.mean(per_str) / 1e6,
        }
    base = res["writers"]["tiff"]
    for name, r in res["writers"].items():
        r["cpu_ratio_vs_tiff"] = r["cpu_us_per_frame"] / base["cpu_us_per_frame"]
        # the same repeat's TIFF writer as the reference (the machine's write-back state
        # drifts between repeats): its median
        r["cpu_ratio_vs_tiff_paired"] = statistics.median(
            c / t for c, t in zip(cpu[name], cpu["tiff"], strict=True))
        r["disk_ratio_vs_tiff"] = r["mb_per_molecule"] / base["mb_per_molecule"]
    if args.encoders:
        sample = np.concatenate(list(videos.values()))[::4]
        res["encoders"] = encoder_survey(sample, args.repeats)
        identical &= all(r["bit_identical"] for r in res["encoders"].values())
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{res['molecules']} molecules ({res['stretched']} stretched), {n_frames} frames "
              f"of {res['frame_shape']} ({res['frames_per_stretched_molecule']} per stretched "
              f"molecule), {args.repeats} repeats, bit-identical: {identical}")
        for name, r in res["writers"].items():
            print(f"  {name:31s} CPU {r['cpu_us_per_frame']:7.0f} µs/frame "
                  f"(×{r['cpu_ratio_vs_tiff']:.2f}, paired ×{r['cpu_ratio_vs_tiff_paired']:.2f})"
                  f"  wall {r['wall_us_per_frame']:7.0f} µs/frame"
                  f"  {r['mb_per_stretched_molecule']:6.2f} MB/stretched molecule "
                  f"(×{r['disk_ratio_vs_tiff']:.3f})")
        for name, r in res.get("encoders", {}).items():
            lossless = "" if r["bit_identical"] else ", NOT LOSSLESS"
            print(f"  encode only: {name:52s} {r['cpu_us_per_frame']:7.0f} µs/frame  size "
                  f"×{r['ratio']:.4f}  ({r['frames']} frames{lossless})")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
