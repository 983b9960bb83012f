"""Shared fixtures: one paper-scenario run reused by several tests (it is deterministic)."""

from __future__ import annotations

import pytest

from formflight.metrics import compute_metrics
from formflight.scenario import load_scenario
from formflight.sim import simulate


@pytest.fixture(scope="session")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="session")
def paper_run(paper):
    res = simulate(paper)
    return res, compute_metrics(res.log, res.wall_s, res.sim_s)
