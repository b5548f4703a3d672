"""``ekstretch track``: offline tracking of a TIFF / OME-TIFF stack into a Parquet table."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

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


@dataclass(frozen=True)
class StackFile:
    """A stack read from disk with the calibration found in its metadata (None if absent)."""

    data: np.ndarray  # (T, rows, cols)
    pixel_um: float | None
    frame_s: float | None


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _ome_calibration(xml: str) -> tuple[float | None, float | None]:
    """Pixel size (µm) and frame interval (s) from OME-XML, None where absent."""
    root = ET.fromstring(xml)
    pixels = next((el for el in root.iter() if _local(el.tag) == "Pixels"), None)
    if pixels is None:
        return None, None
    pixel_um = frame_s = None
    size = pixels.get("PhysicalSizeX")
    unit = pixels.get("PhysicalSizeXUnit", "µm")
    if size is not None and unit in _LENGTH_TO_UM:
        pixel_um = float(size) * _LENGTH_TO_UM[unit]
    inc = pixels.get("TimeIncrement")
    tunit = pixels.get("TimeIncrementUnit", "s")
    if inc is not None and tunit in _TIME_TO_S and float(inc) > 0:
        frame_s = float(inc) * _TIME_TO_S[tunit]
    else:  # fall back to the plane time stamps
        stamps = []
        for el in pixels:
            if _local(el.tag) == "Plane" and el.get("DeltaT") is not None:
                u = el.get("DeltaTUnit", "s")
                if u in _TIME_TO_S and el.get("TheC", "0") == "0" and el.get("TheZ", "0") == "0":
                    stamps.append(float(el.get("DeltaT")) * _TIME_TO_S[u])
        if len(stamps) >= 2:
            dt = float(np.median(np.diff(sorted(stamps))))
            frame_s = dt if dt > 0 else None
    return pixel_um, frame_s


def read_stack(path: Path) -> StackFile:
    """Read a single-channel time series ``(T, rows, cols)`` from a TIFF/OME-TIFF file.

    Pixel size and frame interval come from OME-XML (``PhysicalSizeX``, ``TimeIncrement`` or
    plane ``DeltaT``) or ImageJ metadata (``finterval``, resolution in microns) when present.

    Raises:
        ValueError: if the file holds more than one non-singleton axis besides T, Y, X.
    """
    import tifffile

    with tifffile.TiffFile(path) as tif:
        series = tif.series[0]
        data = series.asarray()
        axes = series.axes
        pixel_um = frame_s = None
        if tif.is_ome and tif.ome_metadata:
            pixel_um, frame_s = _ome_calibration(tif.ome_metadata)
        elif tif.is_imagej and tif.imagej_metadata:
            ij = tif.imagej_metadata
            if ij.get("finterval"):
                frame_s = float(ij["finterval"])
            unit = str(ij.get("unit", "")).replace("\\u00B5", "µ")
            tag = tif.pages[0].tags.get("XResolution")
            if tag is not None and unit in _LENGTH_TO_UM:
                num, den = tag.value
                if num > 0:
                    pixel_um = den / num * _LENGTH_TO_UM[unit]
    keep = [i for i, a in enumerate(axes) if a in "YX" or data.shape[i] > 1]
    data = data.reshape([data.shape[i] for i in keep])
    kept_axes = "".join(axes[i] for i in keep)
    if data.ndim == 2:
        data = data[np.newaxis]
    elif data.ndim != 3:
        raise ValueError(
            f"expected a single-channel time series (T, Y, X), got axes {axes} with shape "
            f"{series.shape}"
        )
    elif kept_axes[-2:] != "YX":
        raise ValueError(f"expected the last two axes to be Y, X, got {axes}")
    return StackFile(data, pixel_um, frame_s)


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
    import tifffile

    try:
        stack = read_stack(stack_path)
    except tifffile.TiffFileError as exc:
        raise click.ClickException(f"cannot read {stack_path} as a TIFF stack: {exc}") from None
    except ValueError as exc:
        raise click.ClickException(f"{stack_path}: {exc}") from None
    except Exception as exc:  # tifffile raises various types for non-TIFF input
        raise click.ClickException(f"cannot read {stack_path} as a TIFF stack: {exc}") from None
    pixel_um = pixel_um if pixel_um is not None else stack.pixel_um
    if pixel_um is None:
        raise click.UsageError("pixel size unknown: pass --pixel-um (no OME/ImageJ metadata)")
    frame_s = frame_ms * 1e-3 if frame_ms is not None else stack.frame_s
    if frame_s is None:
        raise click.UsageError("frame interval unknown: pass --frame-ms (no OME/ImageJ metadata)")
    if stack.data.dtype.kind not in "uif":
        raise click.ClickException(f"{stack_path}: unsupported pixel type {stack.data.dtype}")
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
