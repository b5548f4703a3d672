"""The default tracker gives the same outputs, bit for bit, as before its kernels were made
faster (``tracker_golden.json``, recorded at f963bab on seeded twin frames; see
``golden_tracker.py``)."""

from __future__ import annotations

import json

from .golden_tracker import GOLDEN, outputs


def test_tracker_outputs_equal_the_recorded_ones_on_seeded_twin_frames():
    want = json.loads(GOLDEN.read_text())
    got = json.loads(json.dumps(outputs()))
    assert got.keys() == want.keys()
    for scene in want:
        assert len(got[scene]) == len(want[scene])
        # merged and recovered frames are among them (the float32 re-clustering is covered)
        flags = [r[1] for r in want[scene] if isinstance(r[0], str)]
        assert scene != "dna" or sum(f == 5 for f in flags) >= 5
        for i, (g, w) in enumerate(zip(got[scene], want[scene], strict=True)):
            assert g == w, (scene, i)
