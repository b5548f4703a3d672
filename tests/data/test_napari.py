"""A molecule's video opens in napari (headless: ``napari.components.ViewerModel``, no Qt) with
the OME-Zarr reader plugin ``napari-ome-zarr``: µm per pixel on y and x, the frame time on t,
the axes named, the pixels bit-identical. napari is in the ``test`` extra: a missing napari
fails this test (it is not skipped)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ekstretch.data.reader import open_run

_spec = importlib.util.spec_from_file_location(
    "_dataset_test", Path(__file__).with_name("test_dataset.py"))
assert _spec is not None and _spec.loader is not None
_dataset = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_dataset)


# napari's own models still use pydantic-1-style settings (its warning, not ours)
@pytest.mark.filterwarnings("ignore::pydantic.warnings.PydanticDeprecatedSince20")
def test_a_molecule_video_opens_in_napari_with_um_scale_and_a_time_axis(tmp_path, monkeypatch):
    monkeypatch.setenv("NAPARI_CONFIG", str(tmp_path / "napari_settings.yaml"))
    root = tmp_path / "run"
    images = np.stack(_dataset._write_run(root))  # the dataset writer: 0.2 µm, 0.1-s frames
    video = open_run(root).molecule_folder(1) / "video.ome.zarr"

    import npe2
    from napari.components import ViewerModel

    npe2.PluginManager.instance().discover()
    viewer = ViewerModel()
    layers = viewer.open(str(video), plugin="napari-ome-zarr")
    assert len(layers) == 1
    layer = layers[0]
    assert layer.ndim == 3 and not layer.multiscale
    np.testing.assert_allclose(layer.scale, [0.1, 0.2, 0.2])  # s per frame, µm per pixel
    assert tuple(layer.axis_labels) == ("t", "y", "x")
    assert [str(u) for u in layer.units] == ["second", "micrometer", "micrometer"]
    # the viewer's dims: a time slider over the 6 frames, 0.1 s apart
    t_range = viewer.dims.range[0]
    assert viewer.dims.axis_labels[0] == "t"
    assert t_range.step == 0.1 and round((t_range.stop - t_range.start) / t_range.step) == 5
    np.testing.assert_array_equal(np.asarray(layer.data), images)  # lossless
