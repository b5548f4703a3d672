"""OME-TIFF stacks that OME readers and plain ImageJ open as calibrated time series."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import tifffile

from ekstretch.commands.track import read_stack
from ekstretch.data.video import write_ome_tiff

PIXEL_UM = 0.183
FRAME_S = 0.035


def _frames(n=6, shape=(20, 30)):
    rng = np.random.default_rng(90)
    return [rng.integers(0, 4000, shape).astype(np.uint16) for _ in range(n)]


def _ifd0_descriptions(path):
    """ImageDescription values of the first IFD, in file order, read with struct only (no
    tifffile): the order OME readers (first) and ImageJ's TiffDecoder (last one wins) see."""
    raw = path.read_bytes()
    assert raw[:4] == b"II*\x00", "classic little-endian TIFF (ImageJ opens it)"
    (ifd,) = struct.unpack_from("<I", raw, 4)
    (n,) = struct.unpack_from("<H", raw, ifd)
    out = {}
    for k in range(n):
        tag, typ, count, value = struct.unpack_from("<HHII", raw, ifd + 2 + 12 * k)
        if tag == 270:
            out.setdefault(270, []).append(raw[value : value + count].rstrip(b"\x00").decode())
        elif tag in (282, 283):  # RATIONAL: numerator, denominator at the offset
            num, den = struct.unpack_from("<II", raw, value)
            out[tag] = num / den
        elif tag == 296:
            out[tag] = value & 0xFFFF
    return out


def test_ome_and_imagej_metadata_scale_and_per_frame_times(tmp_path):
    frames = _frames()
    stamps = [0.0, 0.0351, 0.0702, 0.1049, 0.1402, 0.1751]
    path = tmp_path / "video.ome.tif"
    n = write_ome_tiff(path, iter(frames), len(frames), frames[0].shape, PIXEL_UM, FRAME_S,
                       timestamps_s=stamps, exposure_s=0.005)
    assert n == 6 and not (tmp_path / "video.ome.tif.partial").exists()
    with tifffile.TiffFile(path) as tif:
        assert tif.is_ome and tif.is_imagej and not tif.is_bigtiff
        series = tif.series[0]
        assert series.axes == "TYX" and series.shape == (6, 20, 30)
        np.testing.assert_array_equal(series.asarray(), np.stack(frames))
        ij = tif.imagej_metadata
        assert ij["frames"] == ij["images"] == 6 and ij["hyperstack"] is True
        assert ij["unit"] == "micron" and ij["finterval"] == pytest.approx(FRAME_S)
        page = tif.pages[0]
        num, den = page.tags["XResolution"].value
        assert num / den == pytest.approx(1 / PIXEL_UM, rel=1e-6)  # pixels per µm
        assert page.tags["ResolutionUnit"].value == tifffile.RESUNIT.NONE
    # OME-XML through an independent, schema-validating reader (its own TIFF parsing)
    ome_types = pytest.importorskip("ome_types")
    ome = ome_types.from_tiff(path)
    px = ome.images[0].pixels
    assert (px.size_t, px.size_z, px.size_c, px.size_y, px.size_x) == (6, 1, 1, 20, 30)
    assert px.dimension_order.value == "XYCZT"
    assert px.physical_size_x == pytest.approx(PIXEL_UM)
    assert px.physical_size_x_unit.value == "µm" and px.physical_size_y == pytest.approx(PIXEL_UM)
    assert px.time_increment == pytest.approx(FRAME_S) and px.time_increment_unit.value == "s"
    assert [p.the_t for p in px.planes] == list(range(6))
    assert [p.delta_t for p in px.planes] == pytest.approx(stamps)
    assert all(p.exposure_time == pytest.approx(0.005) and p.exposure_time_unit.value == "s"
               for p in px.planes)
    # the raw IFD: OME-XML first, ImageJ description last; resolution px/µm, unit NONE (1)
    raw = _ifd0_descriptions(path)
    first, last = raw[270]
    assert first.startswith("<?xml") and first.endswith("</OME>")
    assert last.startswith("ImageJ=") and "frames=6" in last and "unit=micron" in last
    assert raw[282] == pytest.approx(1 / PIXEL_UM, rel=1e-6) and raw[296] == 1
    # and ekstretch track reads its calibration back
    stack = read_stack(path)
    assert stack.pixel_um == pytest.approx(PIXEL_UM) and stack.frame_s == pytest.approx(FRAME_S)


def test_defaults_streaming_and_bad_input(tmp_path):
    frames = _frames(3)
    path = tmp_path / "a.ome.tif"
    write_ome_tiff(path, (f for f in frames), 3, (20, 30), PIXEL_UM, 0.05)
    with tifffile.TiffFile(path) as tif:
        ome = tif.ome_metadata
    assert 'DeltaT="0.1"' in ome and "ExposureTime" not in ome  # i·frame_s, no exposure
    with pytest.raises(ValueError, match="one value per frame"):
        write_ome_tiff(path, iter(frames), 3, (20, 30), PIXEL_UM, 0.05, timestamps_s=[0, 1])
    with pytest.raises(ValueError, match="frame shape"):
        write_ome_tiff(tmp_path / "b.ome.tif", iter(frames), 3, (20, 31), PIXEL_UM, 0.05)
    with pytest.raises(RuntimeError, match="expected 4 frames"):
        write_ome_tiff(tmp_path / "c.ome.tif", iter(frames), 4, (20, 30), PIXEL_UM, 0.05)
    assert not (tmp_path / "c.ome.tif").exists()
    with pytest.raises(ValueError, match="pixel_um"):
        write_ome_tiff(tmp_path / "d.ome.tif", iter(frames), 3, (20, 30), 0.0, 0.05)
