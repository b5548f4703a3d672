"""Molecule videos as OME-Zarr: lossless, readable by zarr-python and dask, with the OME-NGFF
scale, and crash-safe (a SIGKILL leaves every completed chunk readable)."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap

import dask.array as da
import numpy as np
import pytest
import zarr
from numcodecs import Blosc

from ekstretch.data.writer import DatasetWriter
from ekstretch.data.zarr_video import (
    CODEC,
    FrameEncoder,
    ZarrVideoWriter,
    read_video,
    read_video_frames,
    repair_video,
    video_frame_count,
    video_scale,
    write_zarr_video,
)
from ekstretch.engine import documents


def _stack(n=7, h=40, w=56, seed=3):
    """Camera-like frames: a Gaussian blob over Poisson background, the full 16-bit range at
    the corners (0 and 65535) so that no bit pattern is special-cased."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:h, :w]
    blob = 3000.0 * np.exp(-((x - w / 2) ** 2 + (y - h / 2) ** 2) / 50.0)
    v = rng.poisson(100.0 + blob, size=(n, h, w)).astype(np.uint16)
    v[:, 0, 0], v[:, -1, -1] = 0, 65535
    return v


def test_video_reads_back_bit_identical_with_zarr_and_dask_and_has_the_ome_scale(tmp_path):
    v = _stack()
    path = tmp_path / "video.ome.zarr"
    assert write_zarr_video(path, v, pixel_um=0.16, frame_s=0.02) == len(v)
    group = zarr.open_group(path, mode="r")
    arr = group["0"]
    assert arr.shape == v.shape and arr.dtype == np.uint16 and arr.chunks == (1, 40, 56)
    np.testing.assert_array_equal(arr[:], v)  # lossless, bit for bit
    lazy = da.from_zarr(str(path), component="0")
    assert lazy.chunks[0] == (1,) * len(v)
    np.testing.assert_array_equal(lazy[2:5].compute(), v[2:5])
    ms = group.attrs["ome"]["multiscales"][0]
    assert [(a["name"], a["type"], a["unit"]) for a in ms["axes"]] == [
        ("t", "time", "second"), ("y", "space", "micrometer"), ("x", "space", "micrometer")]
    assert video_scale(path) == {"t_s": 0.02, "y_um": 0.16, "x_um": 0.16}
    assert arr.shards == (32, 40, 56)  # one file per 32 frames
    sharding = json.loads((path / "0" / "zarr.json").read_text())["codecs"]
    assert [c["name"] for c in sharding] == ["sharding_indexed"]
    codecs = sharding[0]["configuration"]["codecs"]
    assert codecs[1]["name"] == "blosc" and codecs[1]["configuration"]["cname"] == "zstd"
    assert codecs[1]["configuration"]["shuffle"] == "shuffle"
    assert codecs[1]["configuration"]["blocksize"] == 40 * 56 * 2  # one block per frame
    # compressed on disk: Poisson noise of σ ≈ 10 ADU carries ≈ 5 of the 16 bits
    on_disk = sum(p.stat().st_size for p in (path / "0" / "c").rglob("*") if p.is_file())
    assert on_disk < 0.6 * v.nbytes
    assert [f.tolist() for f in read_video_frames(path, [0, 6])] == [v[0].tolist(), v[6].tolist()]
    np.testing.assert_array_equal(read_video(path), v)  # the direct chunk decoder
    # an array zarr-python wrote with another layout is read through zarr
    other = tmp_path / "other.zarr"
    arr2 = zarr.create_array(str(other / "0"), shape=v.shape, chunks=(2, 20, 56),
                             dtype="uint16")
    arr2[:] = v
    np.testing.assert_array_equal(read_video(other), v)


def _blosc_chunks(data):
    """The blosc chunks written one after another in ``data`` (each chunk's length is in its
    header), decoded by c-blosc (numcodecs): the check of what the writer put on disk."""
    out, pos = [], 0
    while pos + 16 <= len(data):
        size = struct.unpack_from("<i", data, pos + 12)[0]
        out.append(np.frombuffer(Blosc().decode(data[pos:pos + size]), "<u2"))
        pos += size
    assert pos == len(data)
    return out


def test_the_frame_encoder_writes_blosc_chunks_that_c_blosc_decodes_bit_identically():
    """The zstd-fast encoder assembles blosc chunks itself: c-blosc must read every one back
    exactly — camera-like frames, constant ones, the 16-bit extremes, and noise zstd cannot
    shrink (stored as it is) — and the chunks are no larger than c-blosc's own zstd level 1
    with the same shuffle and block."""
    rng = np.random.default_rng(11)
    shape = (40, 56)
    enc = FrameEncoder(shape, CODEC)
    frames = [*_stack(n=3), np.zeros(shape, np.uint16), np.full(shape, 65535, np.uint16),
              rng.integers(0, 65536, shape, dtype=np.uint16),
              rng.integers(0, 256, shape, dtype=np.uint16)]
    sizes = []
    for f in frames:
        chunk = b"".join(enc.encode(f))
        np.testing.assert_array_equal(np.frombuffer(Blosc().decode(chunk), "<u2"), f.ravel())
        assert struct.unpack_from("<i", chunk, 12)[0] == len(chunk)  # its length in its header
        sizes.append(len(chunk))
    assert sizes[5] <= 2 * 40 * 56 + 16  # incompressible noise: stored, not grown
    # camera frames at the recording's size: no larger than c-blosc's zstd level 1
    big = _stack(n=3, h=448, w=448)
    enc, own = (FrameEncoder((448, 448), CODEC),
                Blosc(cname="zstd", clevel=1, shuffle=Blosc.SHUFFLE, blocksize=2 * 448 * 448))
    ours = sum(len(b"".join(enc.encode(f))) for f in big)
    assert ours <= 1.005 * sum(len(own.encode(f)) for f in big)
    with pytest.raises(ValueError, match="zstd-fast"):
        FrameEncoder(shape, {**CODEC, "shuffle": "bitshuffle"})


def test_the_shape_lags_the_shards_and_repair_recovers_every_complete_chunk(tmp_path):
    v = _stack(n=11)
    path = tmp_path / "v.ome.zarr"
    w = ZarrVideoWriter(path, v.shape[1:], 0.1, 0.05, frames_per_shard=4)
    for f in v:
        w.add(f)
    # no close(): as after a kill, the shape covers the completed shards (frames 0..7) and
    # frames 8..10 are in the shard being written
    assert video_frame_count(path) == 8
    np.testing.assert_array_equal(zarr.open_array(path / "0", mode="r")[:], v[:8])
    partial = path / "0" / "c" / "2" / "0" / "0.partial"
    with open(partial, "ab") as fh:  # a torn write: half of a 12th chunk
        chunk = b"".join(FrameEncoder(v.shape[1:], CODEC).encode(v[0]))
        fh.write(chunk[:len(chunk) // 2])
    (path / "0" / "zarr.json.tmp").write_text("{")  # a torn metadata write
    assert repair_video(path) == 11
    np.testing.assert_array_equal(zarr.open_array(path / "0", mode="r")[:], v)
    np.testing.assert_array_equal(read_video(path), v)
    assert not list(path.rglob("*.tmp")) and not list(path.rglob("*.partial"))
    assert repair_video(path) == 11  # a repaired video stays as it is
    # a damaged chunk header ends the recovered video before it
    w = ZarrVideoWriter(path, v.shape[1:], 0.1, 0.05, frames_per_shard=4)
    for f in v[:7]:
        w.add(f)
    partial = path / "0" / "c" / "1" / "0" / "0.partial"
    data = bytearray(partial.read_bytes())
    second = struct.unpack_from("<i", data, 12)[0]
    data[second:second + 16] = b"garbage garbage!"
    partial.write_bytes(bytes(data))
    assert repair_video(path) == 5
    np.testing.assert_array_equal(zarr.open_array(path / "0", mode="r")[:], v[:5])


def test_a_sigkill_while_recording_leaves_every_completed_chunk_readable(tmp_path):
    """A writer process is killed (SIGKILL) mid-molecule, in its second shard; a resuming
    writer repairs the video and every frame it had written reads back bit-identical (noise
    frames zstd shrinks alternate with ones it cannot, stored as they are)."""
    root = tmp_path / "run"
    root.mkdir()
    script = textwrap.dedent(f"""
        import numpy as np, sys, time
        from ekstretch.data.writer import DatasetWriter
        from ekstretch.engine import documents
        w = DatasetWriter({str(root)!r}, pixel_um=0.2, frame_s=0.1)
        w(documents.make("start", 0.0, run_kind="stretch", settings={{}}, calibration=None,
                         software_version="x", seed=1, backend="sim", hardware_profile=None,
                         plan={{}}, session=1, wall_time_iso="now"))
        rng = np.random.default_rng(5)
        for n in range(100000):
            img = (rng.integers(0, 60000, (24, 32), dtype=np.uint16) if n % 2 else
                   rng.poisson(100.0, (24, 32)).astype(np.uint16))
            w({{"doc": "frame", "seq": n, "t_s": 0.1 * n, "frame": n, "molecule_id": 1,
               "recording": True, "image": img}})
            print(n, flush=True)
            if n >= 40:
                time.sleep(0.01)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            env=env)
    try:
        done = -1
        while done < 45:  # frames 0..done have been handed to the writer and returned
            done = int(proc.stdout.readline())
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    video = root / "molecules" / "mol_00001" / "video.ome.zarr"
    DatasetWriter(root, pixel_um=0.2, frame_s=0.1).close()  # a resume repairs the video
    n = video_frame_count(video)
    assert n >= done + 1
    rng = np.random.default_rng(5)
    expected = np.stack([rng.integers(0, 60000, (24, 32), dtype=np.uint16) if k % 2 else
                         rng.poisson(100.0, (24, 32)).astype(np.uint16) for k in range(n)])
    np.testing.assert_array_equal(zarr.open_array(video / "0", mode="r")[:], expected)


def test_the_dataset_writer_streams_the_molecule_video_frame_by_frame(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    w = DatasetWriter(root, pixel_um=0.2, frame_s=0.1)
    w(documents.make("start", 0.0, run_kind="stretch", settings={}, calibration=None,
                     software_version="x", seed=1, backend="sim", hardware_profile=None,
                     plan={}, session=1, wall_time_iso="now"))
    v = _stack(n=5, h=6, w=8)
    video = root / "molecules" / "mol_00002" / "video.ome.zarr"
    for n, img in enumerate(v):
        w({"doc": "frame", "seq": n, "t_s": 0.1 * n, "frame": n, "molecule_id": 2,
           "recording": True, "image": img})
        # the chunk of each frame is on disk as soon as the writer returns: appended to the
        # shard being written, each one a blosc chunk c-blosc reads back
        chunks = _blosc_chunks((video / "0" / "c" / "0" / "0" / "0.partial").read_bytes())
        np.testing.assert_array_equal(np.stack(chunks), v[:n + 1].reshape(n + 1, -1))
    row = {"molecule_id": 2, "t_start_s": 0.0, "t_end_s": 0.4, "max_extension_um": 8.0,
           "extension_time_s": 0.4, "intensity_adu": 1003.0, "outcome": "stretched",
           "flags": "", "n_frames": 5}
    w(documents.make("molecule_end", 0.5, molecule_id=2, row=row))
    w.close()
    np.testing.assert_array_equal(zarr.open_array(video / "0", mode="r")[:], v)
    assert not (root / "molecules" / "mol_00002" / "frames.partial").exists()


def test_export_writes_ome_tiffs_with_the_same_pixels_and_scale(tmp_path):
    import tifffile
    from click.testing import CliRunner

    from ekstretch.cli import main

    v = _stack(n=4, h=10, w=12)
    mol = tmp_path / "run" / "molecules" / "mol_00003"
    write_zarr_video(mol / "video.ome.zarr", v, pixel_um=0.16, frame_s=0.02)
    res = CliRunner().invoke(main, ["export", str(tmp_path / "run"), "--ome-tiff", "--out",
                                    str(tmp_path / "fiji")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    with tifffile.TiffFile(tmp_path / "fiji" / "mol_00003.ome.tif") as tif:
        np.testing.assert_array_equal(tif.asarray(), v)
        pixels = tif.ome_metadata
    assert 'PhysicalSizeX="0.16"' in pixels and 'TimeIncrement="0.02"' in pixels
