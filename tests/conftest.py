"""Shared fixtures: the paper's configuration and seeded generators."""

import os

import numpy as np
import pytest
from hypothesis import settings

from shields import ShieldConfig

# CI runs the property tests on a fixed sequence of examples, so a green run can be reproduced;
# HYPOTHESIS_PROFILE=explore draws new examples each run (and keeps hypothesis' example database).
settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True)
def _sb3_logs_in_pytest_tmp(monkeypatch, tmp_path_factory):
    """stable-baselines3 makes an empty folder in the system's temp directory for every ``learn`` without a log
    folder (its logger's default, SB3_LOGDIR unset): the tests' go under pytest's own temporary directory."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path_factory.getbasetemp() / "sb3"))


@pytest.fixture
def config() -> ShieldConfig:
    return ShieldConfig()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def random_states(rng: np.random.Generator, n: int, side: float = 3.0, min_gap: float = 0.0) -> np.ndarray:
    """n unicycle states [x, y, v, phi] uniformly in a square, optionally at least min_gap apart."""
    out = []
    while len(out) < n:
        p = rng.uniform(-side, side, 2)
        if min_gap and out and np.min(np.hypot(*(np.array(out)[:, :2] - p).T)) < min_gap:
            continue
        out.append([p[0], p[1], rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)])
    return np.array(out)
