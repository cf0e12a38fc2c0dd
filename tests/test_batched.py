"""Batched rollouts (lasil_pyg.sim.batched): one policy forward per step for several
simulators reproduces their one-at-a-time rollouts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from lasil_pyg.scene import SceneConfig
from lasil_pyg.sim.batched import run_batched
from lasil_pyg.sim.policies import LearnedPolicy
from lasil_pyg.sim.simulator import SimConfig, Simulator


def _noisy_policy_and_reference(period, road, sample: bool):
    """A small policy with origin noise, three seeds and their one-at-a-time rollouts."""
    from lasil_pyg.features import FeatureLayout
    from lasil_pyg.models.policy import GaussianPolicy

    torch.manual_seed(0)
    scene_cfg = SceneConfig(origin_noise_std=1.0)
    net = GaussianPolicy(16, layout=FeatureLayout(), cv_residual=True)
    policy = LearnedPolicy(net, scene_cfg, sample=sample)
    seeds = [3, 4, 5]
    ref = [Simulator(period, road, policy, SimConfig(seed=s), scene_cfg).run(30, 20)
           for s in seeds]
    return policy, scene_cfg, seeds, ref


@pytest.mark.parametrize("sample", [True, False])
def test_batched_rollouts_match_one_at_a_time(toy, sample):
    period, road = toy
    policy, scene_cfg, seeds, ref = _noisy_policy_and_reference(period, road, sample)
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


def test_learner_rollouts_batched_match_one_at_a_time(toy):
    """The training refill's rollouts stepped together give the learner scenes (and
    positions) of the one-at-a-time rollouts."""
    from lasil_pyg.callbacks.rollout import learner_rollout, learner_rollouts
    from lasil_pyg.models.lasil_module import LASILModule

    period, road = toy
    torch.manual_seed(2)
    m = LASILModule(variant="lasil", hidden=16)
    jobs = [(period, 30), (period, 60)]
    one = [learner_rollout(m, p, road, s, 8, 11 + r) for r, (p, s) in enumerate(jobs)]
    together = learner_rollouts(m, jobs, road, 8, 11, batched=True)
    assert m.training  # restored after the eval-mode rollouts
    for a, b in zip(one, together):
        np.testing.assert_allclose(b.pos, a.pos, atol=1e-3, equal_nan=True)
        assert len(a.scenes) == len(b.scenes) > 0
        for sa, sb in zip(a.scenes, b.scenes):
            torch.testing.assert_close(sb.past, sa.past, atol=1e-3, rtol=0)
            torch.testing.assert_close(sb.ctx, sa.ctx, atol=1e-3, rtol=0)


def test_rollout_callback_refills_with_batched_rollouts(tmp_path):
    import lightning.pytorch as pl

    from lasil_pyg.callbacks import LearnerRolloutCallback
    from lasil_pyg.datamodules.pneuma import PneumaDataModule, make_toy_cache
    from lasil_pyg.models.lasil_module import LASILModule

    cache = make_toy_cache(tmp_path / "cache", n_train=2, n_test=1, n_vehicles=16,
                           n_total_steps=90)
    sizes = {}
    for batched in (True, False):
        pl.seed_everything(0)
        m = LASILModule(variant="lasil", hidden=16, buffer_capacity=100, learner_batch_size=2)
        cb = LearnerRolloutCallback(every_n_steps=2, rollout_steps=5, n_rollouts=3,
                                    batched=batched)
        dm = PneumaDataModule(str(cache), batch_size=2, crop_radius=30.0, max_agents=8,
                              val_max_scenes=2)
        pl.Trainer(max_steps=1, accelerator="cpu", logger=False, callbacks=[cb],
                   enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                   default_root_dir=str(tmp_path)).fit(m, dm)
        sizes[batched] = [s.num_nodes for s in m.learner_buffer._scenes]
    assert sizes[True] == sizes[False] and len(sizes[True]) > 5  # three rollouts' scenes


@pytest.mark.parametrize("sample", [True, False])
def test_replicas_match_one_at_a_time(toy, sample):
    """Simulator.run_replicas: the rollouts of several seeds as one simulator state (one
    scene graph per step, no edge between replicas) reproduce the one-replica runs: the
    same activity, exits, counters and (up to float rounding) positions."""
    period, road = toy
    policy, scene_cfg, seeds, ref = _noisy_policy_and_reference(period, road, sample)
    got = Simulator(period, road, policy, SimConfig(), scene_cfg).run_replicas(30, 20, seeds)
    assert len(got) == 3
    for r, g in zip(ref, got):
        np.testing.assert_array_equal(g.agents, r.agents)
        np.testing.assert_array_equal(g.active, r.active)
        np.testing.assert_allclose(g.pos, r.pos, atol=1e-3, equal_nan=True)
        np.testing.assert_array_equal(g.removal_code, r.removal_code)
        np.testing.assert_array_equal(g.entry_step, r.entry_step)
        assert g.counters == r.counters
        np.testing.assert_allclose(g.cross_track, r.cross_track, atol=1e-3)
    if sample:  # different seeds really differ
        assert not np.allclose(got[0].pos, got[1].pos, equal_nan=True)


def test_replicas_never_see_each_other(toy):
    """Every edge of a multi-replica scene joins two agents of the same replica, and the
    recorded learner scenes split into each replica's own scenes."""
    from lasil_pyg.models.policy import GaussianPolicy

    period, road = toy
    torch.manual_seed(1)
    scene_cfg = SceneConfig()
    policy = LearnedPolicy(GaussianPolicy(8), scene_cfg, sample=False)
    sim = Simulator(period, road, policy, SimConfig(record_scenes=True), scene_cfg)
    state = sim.reset(30, 3, seeds=[0, 1])
    scene = state.obs.scene(scene_cfg)
    src, dst = scene.edge_index
    assert bool((state.obs.batch[src] == state.obs.batch[dst]).all())
    assert scene.edge_index.shape[1] > scene.num_nodes  # there are neighbour edges
    while not state.done:
        state = sim.step(state)
    one = Simulator(period, road, policy, SimConfig(record_scenes=True, seed=1),
                    scene_cfg).run(30, 3)
    two = sim.rollouts()
    assert len(two[1].scenes) == len(one.scenes) == 3
    for a, b in zip(one.scenes, two[1].scenes):
        torch.testing.assert_close(b.past, a.past, atol=1e-4, rtol=0)
        assert torch.equal(b.edge_index, a.edge_index)
    with pytest.raises(RuntimeError, match="replicas"):
        sim.rollout()


@pytest.mark.parametrize("sample", [True, False])
def test_episodes_of_several_periods_match_one_at_a_time(toy, sample):
    """Simulator.run_episodes: episodes of two periods (their own light programs), different
    starts, lengths and seeds as one simulator state reproduce their one-episode runs, the
    scenes each saw included (each episode's clock and lights); a shorter episode ends on its
    last step."""
    from lasil_pyg.data.toy import make_toy_period
    from lasil_pyg.sim.simulator import Episode

    period, road = toy
    other, _ = make_toy_period(n_vehicles=30, seed=1, period_id="toy2")
    other.lights = replace(other.lights, green_start=other.lights.green_start + 17.0)
    policy, scene_cfg, _, _ = _noisy_policy_and_reference(period, road, sample)
    cfg = SimConfig(record_scenes=True)
    episodes = [Episode(period, 30, 20, 3), Episode(other, 50, 12, 4), Episode(period, 61, 16, 5)]
    got = Simulator(period, road, policy, cfg, scene_cfg).run_episodes(episodes)
    assert len(got) == 3
    for ep, g in zip(episodes, got):
        r = Simulator(ep.period, road, policy, replace(cfg, seed=ep.seed),
                      scene_cfg).run(ep.start_step, ep.n_steps)
        assert g.n_steps == ep.n_steps + 1
        np.testing.assert_array_equal(g.steps, r.steps)
        np.testing.assert_array_equal(g.agents, r.agents)
        np.testing.assert_array_equal(g.active, r.active)
        np.testing.assert_allclose(g.pos, r.pos, atol=1e-3, equal_nan=True)
        np.testing.assert_array_equal(g.removal_code, r.removal_code)
        np.testing.assert_array_equal(g.removal_step, r.removal_step)
        np.testing.assert_array_equal(g.entry_step, r.entry_step)
        assert g.counters == r.counters
        assert len(g.scenes) == len(r.scenes) > 0
        for sg, sr in zip(g.scenes, r.scenes):
            torch.testing.assert_close(sg.ctx, sr.ctx, atol=1e-3, rtol=0)
    # the light block differs between the two periods' schedules at the same step
    lit = [Simulator(p, road, policy, cfg, scene_cfg).light_state(torch.tensor([0]), 40.0)
           for p in (period, other)]
    assert not torch.equal(lit[0], lit[1])


def test_episodes_refuse_mismatched_periods_and_log_replay(toy):
    from lasil_pyg.sim.policies import LogReplayPolicy
    from lasil_pyg.sim.simulator import Episode

    period, road = toy
    sim = Simulator(period, road, LogReplayPolicy(period), SimConfig())
    with pytest.raises(ValueError, match="finished"):
        sim.reset_episodes([Episode(period, 30, 5), Episode(period, 40, 5)])
    with pytest.raises(ValueError, match="no episode"):
        sim.reset_episodes([])
