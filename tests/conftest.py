"""Shared fixtures: one synthetic world per test session (construction and its road table cost ~1 s)."""

import pytest

from gwdata.synth import World


@pytest.fixture(scope="session")
def world():
    """The default ground-truth world (seed 0, 40 s drive) shared by the converter tests."""
    return World(seed=0, duration_s=40.0)
