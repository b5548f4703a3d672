"""Stack files: truncated, corrupt or non-finite input gives one clear error (or counted
untracked frames), never a traceback and never a quiet table; fuzzed with hypothesis."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekstretch.commands.track import track
from ekstretch.tracking.offline import track_stack
from ekstretch.tracking.stack_io import StackError, StackFile, read_stack, tiff_structure_end

FUZZ = settings(derandomize=True, deadline=2000, database=None, max_examples=100,
                suppress_health_check=[HealthCheck.too_slow])
PIXEL_UM, FRAME_S = 0.183, 0.035


@contextlib.contextmanager
def alarm(seconds: float) -> Iterator[None]:
    def _boom(signum, frame):  # noqa: ARG001
        raise TimeoutError(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, _boom)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _bead_stack(n: int = 40, shape: tuple[int, int] = (48, 48), seed: int = 5) -> np.ndarray:
    """A bright spot at the centre on a noisy background, uint16."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    spot = 3000.0 * np.exp(-((xx - 23.5) ** 2 + (yy - 23.5) ** 2) / (2 * 1.5**2))
    return (100 + spot + rng.normal(0, 3, (n, *shape))).clip(0, 65535).astype(np.uint16)


def _write_kinds(folder: Path, data: np.ndarray) -> dict[str, Path]:
    files = {
        "ome": folder / "s.ome.tif",
        "imagej": folder / "ij.tif",
        "bigtiff": folder / "big.tif",
        "zlib": folder / "zip.tif",
        "tiles": folder / "tiles.tif",
    }
    tifffile.imwrite(files["ome"], data, ome=True, metadata={
        "axes": "TYX", "PhysicalSizeX": PIXEL_UM, "PhysicalSizeY": PIXEL_UM,
        "TimeIncrement": FRAME_S})
    tifffile.imwrite(files["imagej"], data, imagej=True,
                     resolution=(1 / PIXEL_UM, 1 / PIXEL_UM),
                     metadata={"axes": "TYX", "finterval": FRAME_S, "unit": "um"})
    tifffile.imwrite(files["bigtiff"], data, bigtiff=True)
    tifffile.imwrite(files["zlib"], data, compression="zlib")
    tifffile.imwrite(files["tiles"], data, tile=(16, 16))
    return files


@pytest.fixture(scope="module")
def real_files(tmp_path_factory) -> dict[str, bytes]:
    folder = tmp_path_factory.mktemp("stacks")
    data = _bead_stack()
    files = _write_kinds(folder, data)
    out = {}
    for kind, path in files.items():
        s = read_stack(path)  # every kind reads back whole and exact
        assert np.array_equal(s.data, data), kind
        if kind in ("ome", "imagej"):
            assert s.pixel_um == pytest.approx(PIXEL_UM) and s.frame_s == pytest.approx(FRAME_S)
        out[kind] = path.read_bytes()
    return out


def test_truncated_ome_tiff_is_named_truncated(tmp_path, real_files) -> None:
    raw = real_files["ome"]
    cut = tmp_path / "cut.ome.tif"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(StackError) as exc:
        read_stack(cut)
    msg = str(exc.value)
    assert str(cut) in msg and "truncated" in msg and f"ends at {len(raw) // 2} bytes" in msg
    # the command: exit 1, that message, no table — even with the calibration given
    out = tmp_path / "t.parquet"
    res = CliRunner().invoke(track, [str(cut), "--out", str(out), "--pixel-um", "0.183",
                                     "--frame-ms", "35", "--no-progress"])
    assert res.exit_code == 1 and "truncated" in res.output and "pixel size" not in res.output
    assert not out.exists()


def test_structure_end_is_the_file_size_for_whole_files(tmp_path, real_files) -> None:
    for kind, raw in real_files.items():
        p = tmp_path / f"{kind}.tif"
        p.write_bytes(raw)
        size, need, n_ifd = tiff_structure_end(p)
        assert need <= size == len(raw), kind
        assert n_ifd == 40, (kind, n_ifd)  # one IFD per frame


@pytest.mark.parametrize("fill", [np.nan, np.inf, -np.inf])
def test_all_nonfinite_float_stack_is_refused(tmp_path, fill) -> None:
    path = tmp_path / "bad.tif"
    tifffile.imwrite(path, np.full((6, 32, 32), fill, dtype=np.float32))
    with pytest.raises(StackError, match="every frame .6. has non-finite pixels"):
        read_stack(path)
    out = tmp_path / "t.parquet"
    res = CliRunner().invoke(track, [str(path), "--out", str(out), "--pixel-um", "0.1",
                                     "--frame-ms", "10", "--no-progress"])
    assert res.exit_code == 1 and "non-finite" in res.output and not out.exists()
    with pytest.raises(ValueError, match="non-finite"):
        track_stack(np.full((3, 16, 16), fill), 0.1, 0.01)


def test_some_nonfinite_frames_are_counted_and_untracked(tmp_path) -> None:
    data = _bead_stack(n=8).astype(np.float32)
    data[2, 5, 5] = np.nan
    data[6] = np.inf
    path = tmp_path / "some.tif"
    tifffile.imwrite(path, data)
    assert read_stack(path).nonfinite_frames == (2, 6)
    out = tmp_path / "t.parquet"
    res = CliRunner().invoke(track, [str(path), "--out", str(out), "--pixel-um", "0.183",
                                     "--frame-ms", "35", "--json", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "warning: 2 of 8 frames have non-finite pixels" in res.stderr
    assert '"frames_nonfinite": 2' in res.stdout
    df = pd.read_parquet(out)
    assert df["found"].tolist() == [k not in (2, 6) for k in range(8)]
    assert df.loc[df["found"], "x_um"].abs().max() < 0.05  # the spot is at the centre


@pytest.mark.parametrize(
    ("xml_attr", "needle"),
    [('PhysicalSizeX="nan"', "PhysicalSizeX=nan"), ('PhysicalSizeX="-1"', "PhysicalSizeX=-1"),
     ('PhysicalSizeX="abc"', "is not a number"), ('TimeIncrement="inf"', "TimeIncrement=inf")],
)
def test_bad_ome_calibration_is_refused(tmp_path, xml_attr, needle) -> None:
    path = tmp_path / "s.ome.tif"
    tifffile.imwrite(path, _bead_stack(n=2), ome=True, metadata={"axes": "TYX"})
    with tifffile.TiffFile(path) as tif:
        xml = tif.ome_metadata
    key = xml_attr.split("=")[0]
    xml = xml.replace("<Pixels ", f"<Pixels {xml_attr} ", 1) if key not in xml else xml
    tifffile.tiffcomment(path, xml.encode())
    with pytest.raises(StackError, match=needle):
        read_stack(path)


def test_non_files_are_refused(tmp_path) -> None:
    with pytest.raises(StackError, match="not a regular file"):
        read_stack(tmp_path)
    empty = tmp_path / "e.tif"
    empty.write_bytes(b"")
    with pytest.raises(StackError, match="empty"):
        read_stack(empty)
    with pytest.raises(StackError, match="No such file"):
        read_stack(tmp_path / "missing.tif")


# ---------------------------------------------------------------------------------------------
# fuzz
# ---------------------------------------------------------------------------------------------


def _outcome(path: Path) -> StackFile | None:
    with alarm(10):
        try:
            s = read_stack(path)
        except StackError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg, msg
            return None
    assert s.data.ndim == 3 and s.data.dtype.kind in "uif" and s.data.size > 0
    assert not s.nonfinite_frames or len(s.nonfinite_frames) < s.data.shape[0]
    for v in (s.pixel_um, s.frame_s):
        assert v is None or (np.isfinite(v) and v > 0)
    return s


@FUZZ
@given(st.binary(max_size=400))
def test_random_bytes(tmp_path_factory, raw) -> None:
    p = tmp_path_factory.mktemp("fuzz") / "r.tif"
    p.write_bytes(raw)
    _outcome(p)


@FUZZ
@given(st.binary(min_size=8, max_size=300), st.sampled_from([b"II*\x00", b"MM\x00*",
                                                             b"II+\x00\x08\x00\x00\x00"]))
def test_random_bytes_behind_a_tiff_header(tmp_path_factory, raw, header) -> None:
    p = tmp_path_factory.mktemp("fuzz") / "h.tif"
    p.write_bytes(header + raw)
    _outcome(p)


@FUZZ
@given(st.sampled_from(["ome", "imagej", "bigtiff", "zlib", "tiles"]), st.floats(0.0, 1.0))
def test_truncated_real_files_at_random_cut_points(tmp_path_factory, real_files, kind, frac
                                                   ) -> None:
    raw = real_files[kind]
    cut = int(frac * (len(raw) - 1))
    p = tmp_path_factory.mktemp("fuzz") / "c.tif"
    p.write_bytes(raw[:cut])
    assert _outcome(p) is None  # a cut file is never read as a stack
    if cut >= 16:
        with pytest.raises(StackError, match="truncated"):
            read_stack(p)


@FUZZ
@given(st.sampled_from(["ome", "zlib", "tiles", "bigtiff"]),
       st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), min_size=1, max_size=8))
def test_corrupted_bytes_in_real_files(tmp_path_factory, real_files, kind, flips) -> None:
    raw = bytearray(real_files[kind])
    for frac, value in flips:
        raw[int(frac * (len(raw) - 1))] = value
    p = tmp_path_factory.mktemp("fuzz") / "x.tif"
    p.write_bytes(bytes(raw))
    _outcome(p)
