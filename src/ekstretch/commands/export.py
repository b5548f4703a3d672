"""``ekstretch export DIR --ome-tiff``: the molecule videos of a run folder as OME-TIFFs (Fiji)."""

from __future__ import annotations

from pathlib import Path

import click


def export_ome_tiffs(run_dir: str | Path, out: str | Path | None = None,
                     overwrite: bool = False) -> list[Path]:
    """Write every ``molecules/mol_NNNNN/video.ome.zarr`` of ``run_dir`` as an OME-TIFF
    (axes TYX, µm pixel size and frame time from the Zarr's OME-NGFF scale), streamed frame by
    frame. Into ``out/mol_NNNNN.ome.tif`` if ``out`` is given, else beside each Zarr as
    ``video.ome.tif``. An existing TIFF is kept unless ``overwrite``. Returns the files written.
    """
    from ekstretch.data.video import write_ome_tiff
    from ekstretch.data.zarr_video import VIDEO_NAME, open_video, video_scale

    root = Path(run_dir)
    written = []
    for video in sorted((root / "molecules").glob(f"mol_*/{VIDEO_NAME}")):
        dst = (Path(out) / f"{video.parent.name}.ome.tif" if out is not None
               else video.parent / "video.ome.tif")
        if dst.exists() and not overwrite:
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        arr = open_video(video)
        scale = video_scale(video)
        n, h, w = (int(v) for v in arr.shape)
        write_ome_tiff(dst, (arr[k] for k in range(n)), n, (h, w), scale["x_um"],
                       scale["t_s"])
        written.append(dst)
    return written


@click.command()
@click.argument("directory", type=click.Path(exists=True, file_okay=False))
@click.option("--ome-tiff", "ome_tiff", is_flag=True, required=True,
              help="Write each molecule's video as an OME-TIFF (for Fiji/ImageJ).")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Folder for the TIFFs (mol_NNNNN.ome.tif); default: beside each video.")
@click.option("--overwrite", is_flag=True, help="Replace TIFFs that already exist.")
def export(directory: str, ome_tiff: bool, out: str | None, overwrite: bool) -> None:
    """Export the molecule videos of the run folder DIRECTORY (OME-Zarr) for other tools."""
    if not (Path(directory) / "molecules").is_dir():
        raise click.UsageError(f"{directory} has no molecules/ folder (not a stretch or sort "
                               "run?)")
    files = export_ome_tiffs(directory, out, overwrite)
    for f in files:
        click.echo(str(f))
    click.echo(f"{len(files)} OME-TIFF(s) written", err=True)
