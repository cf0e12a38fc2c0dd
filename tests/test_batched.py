"""Batched rollouts (lasil_pyg.sim.batched): one policy forward per step for several
simulators reproduces their one-at-a-time rollouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lasil_pyg.scene import SceneConfig
from lasil_pyg.sim.batched import run_batched
from lasil_pyg.sim.policies import LearnedPolicy
from lasil_pyg.sim.simulator import SimConfig, Simulator


@pytest.mark.parametrize("sample", [True, False])
def test_batched_rollouts_match_one_at_a_time(toy, sample):
    from lasil_pyg.features import FeatureLayout
    from lasil_pyg.models.policy import GaussianPolicy

    period, road = toy
    torch.manual_seed(0)
    scene_cfg = SceneConfig(origin_noise_std=1.0)
    net = GaussianPolicy(16, layout=FeatureLayout(), cv_residual=True)
    policy = LearnedPolicy(net, scene_cfg, sample=sample)
    seeds = [3, 4, 5]
    ref = [Simulator(period, road, policy, SimConfig(seed=s), scene_cfg).run(30, 20)
           for s in seeds]
    sims = [Simulator(period, road, policy, SimConfig(seed=s), scene_cfg) for s in seeds]
    got = run_batched(sims, policy, 30, 20)
    for r, g in zip(ref, got):
        np.testing.assert_array_equal(g.active, r.active)
        np.testing.assert_allclose(g.pos, r.pos, atol=1e-3, equal_nan=True)
        np.testing.assert_array_equal(g.removal_code, r.removal_code)
    if sample:  # different seeds really differ
        assert not np.allclose(got[0].pos, got[1].pos, equal_nan=True)


def test_batched_handles_different_windows_and_empty_steps(toy):
    """Simulators of different start steps' vehicle sets (one with nobody active at the
    start) still step together."""
    from lasil_pyg.models.policy import GaussianPolicy

    period, road = toy
    torch.manual_seed(1)
    scene_cfg = SceneConfig()
    policy = LearnedPolicy(GaussianPolicy(8), scene_cfg, sample=False)
    early = Simulator(period, road, policy, SimConfig(seed=0), scene_cfg)
    ref = Simulator(period, road, policy, SimConfig(seed=0), scene_cfg).run(0, 15)
    got = run_batched([early, Simulator(period, road, policy, SimConfig(seed=1), scene_cfg)],
                      policy, 0, 15)
    assert len(got) == 2
    np.testing.assert_allclose(got[0].pos, ref.pos, atol=1e-3, equal_nan=True)
    assert got[0].n_steps == 16
