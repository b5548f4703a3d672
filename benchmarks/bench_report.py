"""Analysis and report at the paper's scale, and the conformation classifier against the twin.

    python benchmarks/bench_report.py scale --source RUN [--molecules 440] [--work DIR] [--json]
    python benchmarks/bench_report.py conformations [--chains 40] [--seed 1] [--json]

``scale``: builds a synthetic stretch run of ``--molecules`` molecules from a real (small)
``ekstretch stretch`` run ``RUN``: molecule ``i`` copies source molecule ``i mod n`` — its
video hard-linked (copied if the file system refuses), its trajectory with the extension
scaled by a random factor in [0.9, 1.1] plus 0.2 µm Gaussian noise per frame, placed one
molecule per 30 s as in the paper — then times ``ekstretch analyze --json`` and
``ekstretch report`` on it (wall time, this machine). Target: both within 120 s.

``conformations``: T4 chains stretched in the twin (:class:`SimulatedMicroscope`, no inflow;
ideal P feedback on the true centre of mass, 2.2 V/µm at Vs = 50 V, 50 ms frames = exposure,
448×448 ROI). At the first frame whose true (exposure-averaged) extension reaches 30, 50 and
70 % of its final value (median of the last 1 s of ``--stretch-s``), the chain's beads at the
end of that exposure are labelled by :func:`ekstretch.analysis.summary.chain_conformation`
(a geometric rule on the chain), and the rendered camera frame by the report's own path
(:func:`~ekstretch.analysis.summary.molecule_profile` →
:func:`~ekstretch.analysis.stretching.classify_conformation`). Prints the accuracy (exact label,
and coarse: unfolded = dumbbell/half-dumbbell/extended, folded = folded/kinked, coiled) and the
confusion matrix (rows truth, columns image).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ekstretch.data.zarr_video import video_path

FRACTIONS = (0.3, 0.5, 0.7)


# ---------------------------------------------------------------------------------------------
# conformations against the twin
# ---------------------------------------------------------------------------------------------


def simulate_conformations(
    n_chains: int,
    seed: int = 1,
    stretch_s: float = 8.0,
    fractions: tuple[float, ...] = FRACTIONS,
    vs_V: float = 50.0,
    gain_V_per_um: float = 2.2,
    min_excess_fraction: float | None = None,
) -> list[dict[str, Any]]:
    """Stretch ``n_chains`` T4 chains in the twin; one record per chain and fraction with the
    true and image-based labels and extensions (µm). ``min_excess_fraction`` overrides the
    classifier's threshold for a significant end excess (default: its own, 0.05)."""
    from ekstretch.analysis.stretching import ConformationThresholds, classify_conformation
    from ekstretch.analysis.summary import chain_conformation, molecule_profile
    from ekstretch.config import load_settings
    from ekstretch.physics.microscope import SimulatedMicroscope

    th = ConformationThresholds() if min_excess_fraction is None else ConformationThresholds(
        min_excess_fraction=min_excess_fraction)
    records: list[dict[str, Any]] = []
    for c in range(n_chains):
        s = load_settings("t4", overrides={"seed": seed * 1000 + c})
        mic = SimulatedMicroscope(s, inflow=False, prefill=False)
        n = s.tracking.roi_px
        col, row = mic.stagnation_px
        mic.set_roi(int(col) - n // 2, int(row) - n // 2, n, n)
        oid = mic.add_object(0.0, 0.0)
        mic.write_voltages(vs_V, vs_V)
        images, nodes, ext, seeds = [], [], [], []
        n_frames = int(round(stretch_s / s.timing.frame_s))
        for _ in range(n_frames):
            fr = mic.next_frame()
            x = float(fr.truth.x_um[0])
            mic.write_voltages(vs_V + gain_V_per_um * x, vs_V - gain_V_per_um * x)
            images.append(fr.image)
            pos = mic.objects[oid].pos.copy()
            nodes.append(pos)
            ext.append(float(fr.truth.extension_um[0]))
            cc, rr = mic.device_to_sensor_px(pos[:, 0].mean(), pos[:, 1].mean())
            seeds.append((float(cc) - fr.roi[0], float(rr) - fr.roi[1]))
        ext_a = np.asarray(ext)
        t = np.arange(n_frames) * s.timing.frame_s
        final = float(np.median(ext_a[t >= t[-1] - 1.0]))
        pixel = mic.pixel_um
        for f in fractions:
            hits = np.flatnonzero(ext_a >= f * final)
            if hits.size == 0:
                continue
            k = int(hits[0])
            truth = chain_conformation(nodes[k], mic.objects[oid].contour_um)
            prof, _ = molecule_profile(images[k], seeds[k])
            found = prof.size and prof.max() > 0
            res = classify_conformation(prof, pixel, thresholds=th) if found else None
            records.append({
                "chain": c, "fraction": f, "frame": k, "truth": truth,
                "image": res.label if res else "unclassified",
                "true_extension_um": ext_a[k],
                "image_extension_um": res.features.extension_um if res else math.nan,
                "final_extension_um": final,
            })
    return records


def conformation_report(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Accuracy overall and per fraction, confusion counts, extension error."""
    df = pd.DataFrame(records)
    out: dict[str, Any] = {"n": len(df)}
    if not len(df):
        return out
    ok = df["truth"] == df["image"]
    out["accuracy"] = float(ok.mean())
    coarse = {"dumbbell": "unfolded", "half-dumbbell": "unfolded", "extended": "unfolded",
              "folded": "folded", "kinked": "folded", "coiled": "coiled"}
    out["accuracy_coarse"] = float((df["truth"].map(coarse) == df["image"].map(coarse)).mean())
    out["accuracy_by_fraction"] = {str(f): float(g["truth"].eq(g["image"]).mean())
                                   for f, g in df.groupby("fraction")}
    out["truth_counts"] = dict(Counter(df["truth"]))
    out["confusion"] = {
        t: dict(Counter(g["image"])) for t, g in df.groupby("truth")
    }
    err = (df["image_extension_um"] - df["true_extension_um"]).to_numpy(float)
    out["extension_error_median_um"] = float(np.nanmedian(err))
    out["extension_error_abs_p90_um"] = float(np.nanpercentile(np.abs(err), 90))
    return out


# ---------------------------------------------------------------------------------------------
# scale
# ---------------------------------------------------------------------------------------------


def _link(src: Path, dst: Path) -> None:
    if src.is_dir():  # an OME-Zarr video
        shutil.copytree(src, dst, copy_function=_link)
        return
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def make_synthetic_run(source: Path, out: Path, n_molecules: int, seed: int = 0) -> Path:
    """A stretch run of ``n_molecules`` built from ``source``'s recorded molecules."""
    rng = np.random.default_rng(seed)
    src_mols = pd.read_parquet(source / "molecules.parquet")
    src_ids = [int(i) for i in src_mols["molecule_id"]
               if (source / "molecules" / f"mol_{int(i):05d}" / "trajectory.parquet").exists()]
    if not src_ids:
        raise SystemExit(f"{source} holds no recorded molecule")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source / "run.json", out / "run.json")
    (out / "molecules").mkdir(exist_ok=True)
    rows = []
    by_id = src_mols.set_index("molecule_id")
    for i in range(1, n_molecules + 1):
        sid = src_ids[(i - 1) % len(src_ids)]
        sfolder = source / "molecules" / f"mol_{sid:05d}"
        folder = out / "molecules" / f"mol_{i:05d}"
        folder.mkdir(exist_ok=True)
        video = video_path(sfolder)
        _link(video, folder / video.name)
        traj = pd.read_parquet(sfolder / "trajectory.parquet")
        src_row = by_id.loc[sid].to_dict()
        t_on = 30.0 * i
        traj["t_s"] = traj["t_s"] - float(src_row["t_start_s"]) + t_on
        scale = rng.uniform(0.9, 1.1)
        traj["extension_um"] = (traj["extension_um"] * scale
                                + rng.normal(0.0, 0.2, len(traj))).clip(lower=0.0)
        traj.to_parquet(folder / "trajectory.parquet", index=False)
        row = {**src_row, "molecule_id": i, "t_start_s": t_on,
               "t_end_s": float(traj["t_s"].iloc[-1]),
               "max_extension_um": float(traj["extension_um"].max())}
        rows.append(row)
    pd.DataFrame(rows).to_parquet(out / "molecules.parquet", index=False)
    return out


def time_scale(source: Path, n_molecules: int, work: Path | None) -> dict[str, Any]:
    """Build the synthetic run and time analyze --json and report (CLI, in-process)."""
    from click.testing import CliRunner

    from ekstretch.commands.analyze import analyze, report

    base = Path(tempfile.mkdtemp(prefix="ek_bench_report_")) if work is None else work
    run = base / f"run_{n_molecules}"
    if run.exists():
        shutil.rmtree(run)
    t0 = time.perf_counter()
    make_synthetic_run(source, run, n_molecules)
    t_build = time.perf_counter() - t0
    runner = CliRunner()
    t0 = time.perf_counter()
    res = runner.invoke(analyze, [str(run), "--json"], catch_exceptions=False)
    t_analyze = time.perf_counter() - t0
    if res.exit_code:
        raise SystemExit(res.output)
    numbers = json.loads(res.output)
    t0 = time.perf_counter()
    res = runner.invoke(report, [str(run)], catch_exceptions=False)
    t_report = time.perf_counter() - t0
    if res.exit_code:
        raise SystemExit(res.output)
    size = (run / "report.html").stat().st_size
    out = {
        "molecules": n_molecules, "build_s": t_build, "analyze_s": t_analyze,
        "report_s": t_report, "report_MB": size / 1e6,
        "molecules_recorded": numbers["molecules_recorded"],
        "conformation_counts": numbers["conformation_counts"],
        "within_target": t_analyze <= 120 and t_report <= 120, "cpus": os.cpu_count(),
    }
    if work is None:
        shutil.rmtree(base, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    sc = sub.add_parser("scale", help="time analyze/report on a synthetic 440-molecule run")
    sc.add_argument("--source", type=Path, required=True, help="a real ekstretch stretch run")
    sc.add_argument("--molecules", type=int, default=440)
    sc.add_argument("--work", type=Path, default=None, help="keep the synthetic run here")
    sc.add_argument("--json", action="store_true")
    cf = sub.add_parser("conformations", help="image classifier vs twin ground truth")
    cf.add_argument("--chains", type=int, default=40)
    cf.add_argument("--seed", type=int, default=1)
    cf.add_argument("--stretch-s", type=float, default=8.0)
    cf.add_argument("--min-excess", type=float, default=None,
                    help="classifier's min_excess_fraction (default: its own)")
    cf.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.what == "scale":
        out = time_scale(args.source, args.molecules, args.work)
    else:
        t0 = time.perf_counter()
        out = conformation_report(simulate_conformations(args.chains, args.seed, args.stretch_s,
                                                          min_excess_fraction=args.min_excess))
        out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
