"""bench/bench_learn.py's default profile trains 2-plan long enough for the proposal scorer to rank.

At 60 2-plan steps the scorer's logits still carry their random initial order (spread about 0.09 across the 16
proposals; it picked one and the same wrong slot on every clip, 12.8 m held-out L2 avg against constant velocity's
3.89 m); at 200 it picks the best proposal on every held-out clip (1.74 m). docs/benchmarks.md, "Learning".
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import bench_learn  # noqa: E402


def test_full_profile_trains_2_plan_for_200_steps():
    assert bench_learn.PROFILES["full"]["steps"]["2-plan"] >= 200
