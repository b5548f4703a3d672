"""The molecule-video writer: OME-Zarr (today) against the raw + OME-TIFF writer it replaced.

    python benchmarks/bench_video_writer.py --source RUN_DIR [--repeats 3] [--json]

RUN_DIR is a stretch run with recorded molecules (e.g. ``ekstretch stretch --duration 2min
--seed 1 --out RUN_DIR``; its videos may be OME-Zarr or OME-TIFF). Every recorded molecule's
frames are loaded into memory once; then, in the same process and interleaved repeat by repeat,
each molecule is written

* ``tiff``: as the writer did before OME-Zarr — each frame appended to a raw ``frames.partial``
  as it arrives, then at the molecule's end streamed into ``video.ome.tif`` and the raw file
  removed;
* ``zarr``: as :class:`ekstretch.data.writer.MoleculeRecording` does now — each frame
  blosc-zstd-compressed (the default codec: byte shuffle, one blosc block per frame) and
  written as its own chunk of ``video.ome.zarr`` as it arrives;
* ``zarr_bitshuffle``: the previous default (bit shuffle, 256 KiB blocks: faster, larger);
* ``zarr_shuffle_autoblock``: byte shuffle with blosc's automatic (small) blocks.

``--molecules N`` takes the first N recorded molecules only (memory: all frames are held).

Reported: CPU per frame (``time.process_time``: user + system of this process, so blosc's
threads and the kernel's write work count) and wall per frame, the median over repeats, the
ratio zarr/tiff, the disk per molecule (bytes of its files) and per *stretched* molecule
(outcome ``stretched`` in molecules.parquet), and the read-back check (bit-identical).
Targets: disk per stretched molecule ≤ 8 MB, CPU per frame ≤ 1.05 × the TIFF writer's.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ekstretch.data.video import write_ome_tiff
from ekstretch.data.zarr_video import (
    FRAMES_PER_SHARD,
    ZarrVideoWriter,
    open_video,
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", required=True, type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--molecules", type=int, default=None)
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
    res: dict = {"source": str(src), "molecules": len(videos), "stretched": len(stretched),
                 "frames": n_frames, "frame_shape": list(next(iter(videos.values())).shape[1:]),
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
    for r in res["writers"].values():
        r["cpu_ratio_vs_tiff"] = r["cpu_us_per_frame"] / base["cpu_us_per_frame"]
        r["disk_ratio_vs_tiff"] = r["mb_per_molecule"] / base["mb_per_molecule"]
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{res['molecules']} molecules ({res['stretched']} stretched), {n_frames} frames "
              f"of {res['frame_shape']}, {args.repeats} repeats, bit-identical: {identical}")
        for name, r in res["writers"].items():
            print(f"  {name:31s} CPU {r['cpu_us_per_frame']:7.0f} µs/frame "
                  f"(×{r['cpu_ratio_vs_tiff']:.2f})  wall {r['wall_us_per_frame']:7.0f} µs/frame"
                  f"  {r['mb_per_stretched_molecule']:6.2f} MB/stretched molecule "
                  f"(×{r['disk_ratio_vs_tiff']:.3f})")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
