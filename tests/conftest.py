"""Shared fixtures: small synthetic inputs generated on the fly (never ../shared)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("WANDB_MODE", "offline")


@pytest.fixture
def toy():
    """(PeriodData, StraightRoad) of ~40 vehicles on an analytic straight road."""
    from lasil_pyg.data.toy import make_toy_period

    return make_toy_period()
