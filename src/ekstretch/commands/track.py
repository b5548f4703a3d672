"""``ekstretch track``: offline tracking of a TIFF / OME-TIFF stack into a Parquet table."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click

from ekstretch.tracking.stack_io import StackError, StackFile, check_calibration, read_stack

__all__ = ["StackFile", "read_stack", "track"]


class PointType(click.ParamType):
    """``X,Y`` pixel coordinates as a pair of floats."""

    name = "X,Y"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None):
        if isinstance(value, tuple):
            return value
        try:
            x_str, y_str = str(value).split(",")
            x, y = float(x_str), float(y_str)
        except ValueError:
            self.fail(
                f"{value!r} is not of the form X,Y (two numbers in pixels, e.g. 256,240)",
                param,
                ctx,
            )
        if not (math.isfinite(x) and math.isfinite(y)):
            self.fail(f"{value!r}: X and Y must be finite", param, ctx)
        return (x, y)


def _summary(df: Any, out: Path, pixel_um: float, frame_s: float) -> dict[str, Any]:
    found = df[df["found"]]
    n = len(df)
    status_counts = {str(k): int(v) for k, v in df["status"].value_counts().sort_index().items()}

    def stat(series: Any, fn: str) -> float:
        return float(getattr(series, fn)()) if len(series) else math.nan

    return {
        "frames": n,
        "frames_found": int(len(found)),
        "found_fraction": len(found) / n if n else 0.0,
        "pixel_um": pixel_um,
        "frame_s": frame_s,
        "x_mean_um": stat(found["x_um"], "mean"),
        "x_std_um": stat(found["x_um"], "std"),
        "y_mean_um": stat(found["y_um"], "mean"),
        "y_std_um": stat(found["y_um"], "std"),
        "extension_x_median_um": stat(found["extension_x_um"], "median"),
        "n_pixels_median": stat(found["n_pixels"], "median"),
        "frames_merged": int(df["merged"].sum()),
        "frames_jumped": int(df["jumped"].sum()),
        "frames_recovered": int(df["recovered"].sum()),
        "status_counts": status_counts,
        "out": str(out),
    }


@click.command("track")
@click.argument(
    "stack_path", metavar="STACK.tif", type=click.Path(exists=True, dir_okay=False, path_type=Path)
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="Output table (Parquet), e.g. tracks.parquet.",
)
@click.option(
    "--pixel-um",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Pixel size in the sample plane, µm (default: from OME/ImageJ metadata).",
)
@click.option(
    "--stagnation-point",
    type=PointType(),
    default=None,
    help="Stagnation point X,Y in pixels (col,row); default: image centre.",
)
@click.option(
    "--threshold",
    type=float,
    default=None,
    help="Fixed threshold, ADU (default: automatic, local median + k·sigma per frame).",
)
@click.option(
    "--k-sigma",
    type=click.FloatRange(min=0),
    default=None,
    help="Automatic threshold factor (default 3.5 on the smoothed image, 5 with "
    "--no-prefilter).",
)
@click.option(
    "--no-prefilter",
    is_flag=True,
    help="Cluster the raw frame (the paper's binary image) instead of the 3x3-smoothed one.",
)
@click.option(
    "--no-identity-check",
    is_flag=True,
    help="Do not flag (and recover) merged / jumped clusters.",
)
@click.option(
    "--frame-ms",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Frame interval, ms (default: from OME/ImageJ metadata).",
)
@click.option(
    "--neighborhood",
    type=click.IntRange(min=3),
    default=5,
    show_default=True,
    help="Density neighbourhood side, px (odd).",
)
@click.option(
    "--min-density",
    type=click.IntRange(min=0),
    default=6,
    show_default=True,
    help="Minimum other bright pixels in the neighbourhood.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--no-progress", is_flag=True, help="Hide the progress bar.")
def track(
    stack_path: Path,
    out: Path,
    pixel_um: float | None,
    stagnation_point: tuple[float, float] | None,
    threshold: float | None,
    k_sigma: float | None,
    no_prefilter: bool,
    no_identity_check: bool,
    frame_ms: float | None,
    neighborhood: int,
    min_density: int,
    as_json: bool,
    no_progress: bool,
) -> None:
    """Track the object in every frame of STACK.tif and write one row per frame to --out."""
    from tqdm import tqdm

    from ekstretch.tracking.offline import track_stack

    if neighborhood % 2 == 0:
        raise click.BadParameter("must be odd", param_hint="--neighborhood")
    if min_density > neighborhood**2 - 1:
        raise click.BadParameter(
            f"at most {neighborhood**2 - 1} for a {neighborhood}x{neighborhood} neighbourhood",
            param_hint="--min-density",
        )
    try:
        stack = read_stack(stack_path)
        pixel_um = pixel_um if pixel_um is not None else stack.pixel_um
        frame_s = frame_ms * 1e-3 if frame_ms is not None else stack.frame_s
        check_calibration(pixel_um, frame_s, str(stack_path))
    except StackError as exc:
        raise click.ClickException(str(exc)) from None
    if pixel_um is None:
        raise click.UsageError("pixel size unknown: pass --pixel-um (no OME/ImageJ metadata)")
    if frame_s is None:
        raise click.UsageError("frame interval unknown: pass --frame-ms (no OME/ImageJ metadata)")
    if stack.nonfinite_frames:
        bad = stack.nonfinite_frames
        shown = ", ".join(str(i) for i in bad[:10]) + (", …" if len(bad) > 10 else "")
        click.echo(f"warning: {len(bad)} of {stack.data.shape[0]} frames have non-finite pixels "
                   f"(NaN or ±inf) and are reported untracked: frames {shown}", err=True)
    n_frames = stack.data.shape[0]
    df = track_stack(
        stack.data,
        pixel_um,
        frame_s,
        stagnation_px=stagnation_point,
        threshold=threshold,
        neighborhood=neighborhood,
        min_density=min_density,
        k_sigma=k_sigma,
        prefilter=False if no_prefilter else None,
        identity_check=not no_identity_check,
        progress=lambda it: tqdm(
            it, total=n_frames, desc="tracking", unit="frame", disable=no_progress, leave=False
        ),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    df.to_parquet(out, index=False)
    summary = _summary(df, out, pixel_um, frame_s)
    summary["frames_nonfinite"] = len(stack.nonfinite_frames)
    if as_json:
        clean = {
            k: None if isinstance(v, float) and math.isnan(v) else v for k, v in summary.items()
        }
        click.echo(json.dumps(clean, indent=2))
        return
    click.echo(
        f"tracked {summary['frames']} frames ({pixel_um:g} µm/px, {frame_s * 1e3:g} ms/frame): "
        f"object found in {summary['frames_found']} ({100 * summary['found_fraction']:.0f} %)"
    )
    if summary["frames_found"]:
        click.echo(
            f"  x = {summary['x_mean_um']:+.3f} ± {summary['x_std_um']:.3f} µm, "
            f"y = {summary['y_mean_um']:+.3f} ± {summary['y_std_um']:.3f} µm, "
            f"median extension_x = {summary['extension_x_median_um']:.2f} µm"
        )
    if summary["frames_merged"] or summary["frames_jumped"]:
        click.echo(
            f"  identity check: {summary['frames_merged']} frames merged, "
            f"{summary['frames_jumped']} jumped, {summary['frames_recovered']} recovered"
        )
    click.echo(f"  wrote {out}")
