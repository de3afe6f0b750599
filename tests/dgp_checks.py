"""Checks shared by the ParallelDomain and RealDriveSim tests (both DGP-style, stems as frame tokens)."""

import numpy as np


def assert_half_second_chains(clips, scene_info, time_source: str, step: int, n_frames: int = 8):
    """Every clip is ``n_frames`` frames ``step`` source frames (0.5 s) apart, and every frame with room for a
    clip after it starts exactly one, whatever its phase."""
    stems, stamps = scene_info["stems"], scene_info["timestamps_us"]
    starts = []
    for c in clips:
        m = c["meta"]
        assert m["time_source"] == time_source
        i0 = stems.index(m["frame_tokens"][0])
        starts.append(i0)
        assert m["frame_tokens"] == stems[i0:i0 + n_frames * step:step]
        assert m["timestamps_us"] == stamps[i0:i0 + n_frames * step:step]
        assert np.all(np.diff(m["timestamps_us"]) == 500_000)
    assert sorted(starts) == list(range(len(stems) - (n_frames - 1) * step))
