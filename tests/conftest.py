"""Shared fixtures (keep this small: module-specific fixtures belong in the test module)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

# the property tests draw the same examples on every run (CI, a user's check of an install): a
# failure is reproducible, not a new random draw. HYPOTHESIS_PROFILE=explore draws new ones.
settings.register_profile("carmcheck", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "carmcheck"))


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh seeded generator for each test."""
    return np.random.default_rng(20260313)


@pytest.fixture(scope="session")
def default_scene():
    """The paper's simulated scene with carmcheck's defaults (seed 0)."""
    from carmcheck.study.simulation import SimulationParams, build_scene

    return build_scene(SimulationParams())


@pytest.fixture
def runner():
    """A typer CliRunner (stdout and stderr kept apart)."""
    from typer.testing import CliRunner

    return CliRunner()
