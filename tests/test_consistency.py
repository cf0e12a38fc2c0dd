"""Train/simulation consistency: under the log replay, the scene the simulator builds at a
step must be the expert scene ``scene_from_period`` builds from the cache at that step.

A learned policy is trained on ``scene_from_period`` scenes and driven on the simulator's;
any difference (route progress, waypoint spacing, light edge, heading, history at entry)
is a train/test mismatch the policy never saw.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lasil_pyg.scene import SceneConfig, scene_from_period
from lasil_pyg.sim.policies import LogReplayPolicy
from lasil_pyg.sim.simulator import Episode, SimConfig, Simulator

_FIELDS = ("past", "past_mask", "ctx", "origin", "heading", "agent", "vtype", "edge_index",
           "edge_attr")


class _ReplayWithScenes(LogReplayPolicy):
    """The log replay, plus a scene config so the simulator builds (and records) scenes."""

    def __init__(self, period, scene_cfg):
        super().__init__(period)
        self.scene_cfg = scene_cfg


def _replay_scenes(period, cfg: SceneConfig, start: int, n_steps: int, surface=None):
    sim = Simulator(period, surface, _ReplayWithScenes(period, cfg),
                    SimConfig(record_scenes=True), cfg)
    ro = sim.run(start, n_steps)
    return ro, [(start + k, sc) for k, sc in enumerate(ro.scenes)]


def _compare(sim_scene, ref, atol: float = 1e-4) -> dict[str, float]:
    """Max abs difference per attribute (inf on a shape mismatch)."""
    out = {}
    for name in _FIELDS:
        a, b = getattr(sim_scene, name), getattr(ref, name)
        if a.shape != b.shape:
            out[name] = float("inf")
            continue
        out[name] = float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    return out


def test_replay_scenes_equal_expert_scenes_toy(toy):
    period, road = toy
    cfg = SceneConfig()
    ro, scenes = _replay_scenes(period, cfg, start=20, n_steps=60, surface=road)
    assert len(scenes) > 0 and sum(sc.num_nodes for _, sc in scenes) > 200
    for s, sc in scenes:
        # the same agents in the same order: every active vehicle except those at their
        # last recorded step (the replay ends them there, before they plan)
        missing = np.setdiff1d(period.active_at(s), sc.agent.numpy())
        assert (period.last_step[missing] == s).all(), f"step {s}: agents missing"
        ref = scene_from_period(period, s, cfg, agents=sc.agent.numpy())
        assert torch.equal(sc.agent, ref.agent), f"step {s}: agents differ"
        diff = _compare(sc, ref)
        bad = {k: v for k, v in diff.items() if v > 1e-4}
        assert not bad, f"step {s}: simulator scene differs from scene_from_period: {bad}"


def test_replay_progress_follows_cache_toy(toy):
    """The simulator's route progress equals the cache's ``prog`` at every replayed step."""
    period, _ = toy
    sim = Simulator(period, None, LogReplayPolicy(period), SimConfig(), SceneConfig())
    mism = []

    def check(s, simr):
        idx = torch.nonzero(simr.state == 1).squeeze(1)
        veh = simr.veh_np[idx.numpy()]
        ci, ok = period.point_index(veh, np.array([s + 1]))
        d = simr.prog[idx].numpy()[ok[:, 0]] - np.asarray(period.prog)[ci[ok[:, 0], 0]]
        mism.append(d)

    sim.run(0, 150, callback=check)
    d = np.concatenate(mism)
    assert len(d) > 500 and (d == 0).all()


@pytest.mark.slow
def test_replay_scenes_equal_expert_scenes_tiny_synth(tiny_synth, tmp_path):
    """On SUMO traffic with junctions, turns and lights (prepared with the net's programs).

    ``prepare`` computes ``prog`` with the simulator's own progress rule from each track's
    first point (cache format 2), so the replayed scenes are the expert scenes exactly.
    (Format 1 searched near the map matcher's position instead: 2.5 % of agent-steps had
    another progress on the tiny preset.)
    """
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.data.prepare import prepare

    prepare(tiny_synth / "raw", tiny_synth / "network.net.xml", tmp_path / "cache",
            lights_from_net=True, progress=False)
    cache = Cache(tmp_path / "cache")
    cfg = SceneConfig()
    wp = cfg.layout.ctx_slices["waypoints"]
    n_rows = n_wp_rows = 0
    for pid in cache.period_ids():
        period = cache.period(pid)
        start = int(np.min(period.first_step))
        n = min(100, period.n_total_steps - start - 1)
        _, scenes = _replay_scenes(period, cfg, start, n)
        for s, sc in scenes:
            # the replay ends a vehicle at its last recorded step (so the rollout equals the
            # log), before it plans: it is absent from that step's scene, nothing else is
            missing = np.setdiff1d(period.active_at(s), sc.agent.numpy())
            assert (period.last_step[missing] == s).all(), f"{pid} step {s}: agents missing"
            ref = scene_from_period(period, s, cfg, agents=sc.agent.numpy())
            diff = _compare(sc, ref)
            for name in ("past", "past_mask", "origin", "heading", "vtype", "edge_index",
                         "edge_attr"):
                assert diff[name] <= 1e-4, f"{pid} step {s}: {name} differs by {diff[name]}"
            rows = (sc.ctx - ref.ctx).abs().max(dim=1).values > 1e-3
            n_rows += sc.num_nodes
            n_wp_rows += int(rows.sum())
            if rows.any():
                # only a route-progress difference may explain a context difference: the
                # waypoints must then differ too (the light follows the progress' edge)
                wpd = (sc.ctx[rows, wp] - ref.ctx[rows, wp]).abs().max(dim=1).values
                assert bool((wpd > 1e-3).all()), f"{pid} step {s}: context differs " \
                    "without a progress difference"
    assert n_rows > 500
    assert n_wp_rows == 0, f"{n_wp_rows}/{n_rows} agent-steps with another progress"


def test_learned_policy_frame_to_world_is_equivariant(toy):
    """Rotating and translating the whole world rotates and translates the plan (the policy
    sees only agent-frame features), and the mean plan's first step equals the network's
    frame mean mapped by ``o + R mu``."""
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import frame_to_world
    from lasil_pyg.sim.policies import LearnedPolicy

    period, _ = toy
    torch.manual_seed(0)
    cfg = SceneConfig()
    net = GaussianPolicy(hidden=16, layout=cfg.layout)
    pol = LearnedPolicy(net, cfg, sample=False)
    sim = Simulator(period, None, pol, SimConfig(), cfg)
    sim._setup([Episode(period, 40, 1)])
    sim.state[sim.enter_step <= 40] = 1
    idx = torch.nonzero(sim.state == 1).squeeze(1)
    obs = sim.observe(idx, 40)
    plan = pol.plan(obs)
    sc = obs.scene(cfg)
    with torch.no_grad():
        mean, _ = net(sc)
    assert torch.allclose(plan, frame_to_world(mean, sc.origin, sc.heading), atol=1e-4)

    th = 0.7
    rot = torch.tensor([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]], dtype=torch.float32)
    shift = torch.tensor([123.0, -45.0])

    def tf(x):
        return x @ rot.T + shift

    obs2 = type(obs)(step=obs.step, agents=obs.agents,
                     past_world=torch.where(obs.past_mask[..., None], tf(obs.past_world),
                                            torch.zeros(())),
                     past_mask=obs.past_mask, vtype=obs.vtype, dest=tf(obs.dest),
                     waypoints=tf(obs.waypoints), waypoint_width=obs.waypoint_width,
                     light=obs.light, dt=obs.dt, sample=False, speed=obs.speed)
    plan2 = pol.plan(obs2)
    assert torch.allclose(plan2, tf(plan), atol=1e-2)
