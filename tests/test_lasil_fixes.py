"""Regression tests of the LASIL defects found in review (issue 10); each fails on the old code.

1. projection keeps a vehicle in its own route corridor (a junction where the nearest lane
   is a crossing road);
2. the VAE trains on origin-perturbed frames, clipping is per network, the decoder reads the
   past mask and augmentation samples the decoder;
3. augmentation moves the vehicle: the policy's frame is centred on the augmented position;
5. the demo configs train on whole scenes (the 60 m crop gave ~5 agents);
(6, validation day: tests/test_datamodule.py; metrics: tests/test_metrics.py.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch_geometric.data import Batch

from lasil_pyg.models.lasil_module import LASILModule, clip_per_network
from lasil_pyg.scene import SceneConfig, frame_to_world, reframe, scene_from_period
from lasil_pyg.sim.postprocess import project_to_corridor
from lasil_pyg.sim.simulator import SimConfig

TINY = dict(hidden=16, latent_dim=4)


# ------------------------------------------------------------------ 1. route corridor
def _junction():
    """A route that comes from the west along y = 0 and turns north at the junction (0, 0);
    a crossing road continues east along y = 0 (not on the route). Road width 6 m."""
    west = np.stack([np.arange(-40.0, 0.0, 2.0), np.zeros(20)], 1)
    north = np.stack([np.zeros(21), np.arange(0.0, 42.0, 2.0)], 1)
    centre = torch.as_tensor(np.concatenate([west, north]))[None]
    return centre, torch.full(centre.shape[:2], 6.0, dtype=centre.dtype)


def test_corridor_projection_keeps_the_route_at_a_junction():
    centre, width = _junction()
    # a sampled plan that overshoots the turn onto the crossing road (east of the junction):
    # its nearest lane is the crossing road, the route corridor keeps it on the turn
    plan = torch.tensor([[[-4.0, 0.5], [-1.0, 1.0], [10.0, 1.0], [20.0, 4.0]]],
                        dtype=centre.dtype)
    out = project_to_corridor(plan, centre, width)
    # points inside the corridor do not move
    torch.testing.assert_close(out[0, :2], plan[0, :2])
    # (10, 1) is 10 m east of the northbound route: it moves to 3 m (half width) from the
    # route's centre line, i.e. onto the route's road, not the crossing road at y = 0..1
    assert out[0, 2, 0] == pytest.approx(3.0, abs=2e-3)
    assert out[0, 2, 1] == pytest.approx(1.0, abs=1e-6)
    assert out[0, 3, 0] == pytest.approx(3.0, abs=2e-3)
    # the projected points lie within half a width of the northbound centre line x = 0
    assert (out[0, 2:, 0].abs() <= 3.0).all()


def test_corridor_projection_properties():
    rng = np.random.default_rng(0)
    centre = torch.as_tensor(np.cumsum(rng.normal(0, 2, (3, 15, 2)), axis=1))
    width = torch.as_tensor(rng.uniform(2, 8, (3, 15)))
    pts = centre[:, 4:9] + torch.as_tensor(rng.normal(0, 10, (3, 5, 2)))
    once = project_to_corridor(pts, centre, width)
    twice = project_to_corridor(once, centre, width)
    torch.testing.assert_close(once, twice)  # idempotent: projected points are inside
    assert project_to_corridor(pts[:0], centre[:0], width[:0]).shape == (0, 5, 2)
    single = project_to_corridor(pts[:, :1], centre[:, :1], width[:, :1])
    assert ((single[:, 0] - centre[:, 0]).norm(dim=-1) <= width[:, 0] / 2 + 1e-6).all()


def test_simulator_projects_into_the_route_by_default(toy):
    """The default is the route corridor; "any road" stays as a named option."""
    from lasil_pyg.sim.policies import ConstantVelocityPolicy
    from lasil_pyg.sim.simulator import Simulator

    assert SimConfig().projection == "route"
    with pytest.raises(ValueError, match="projection"):
        SimConfig(projection="nearest")
    period, road = toy

    class Wild(ConstantVelocityPolicy):  # plans 8 m to the side of the route
        def plan(self, obs):
            p = super().plan(obs)
            return p + torch.tensor([0.0, 8.0], dtype=p.dtype)

    for mode in ("route", "road"):
        sim = Simulator(period, road, Wild(), SimConfig(projection=mode, lqr=False))
        ro = sim.run(20, 30)
        pts = ro.pos[np.isfinite(ro.pos).all(-1)]
        assert (road.distance_to_road(pts.astype(np.float64)) < 0.01).all(), mode
    # without a surface the route corridor still applies (it needs only the routes)
    ro = Simulator(period, None, Wild(), SimConfig(lqr=False)).run(20, 30)
    pts = ro.pos[np.isfinite(ro.pos).all(-1)]
    assert (road.distance_to_road(pts.astype(np.float64)) < 0.01).all()


# ------------------------------------------------------------------ 2./3. the VAE
@pytest.fixture
def expert_batch(toy):
    period, _ = toy
    cfg = SceneConfig()
    return Batch.from_data_list([scene_from_period(period, s, cfg) for s in (60, 90)])


def test_vae_sees_origin_perturbed_frames(expert_batch, monkeypatch):
    """The last past point is (0, 0) only without origin noise; the VAE must see the noise."""
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", origin_noise_std=2.0, **TINY)
    seen = {}
    orig = m.vae.loss_terms

    def spy(data, *a, **k):
        seen["last"] = data.past[:, -1].clone()
        return orig(data, *a, **k)

    monkeypatch.setattr(m.vae, "loss_terms", spy)
    assert torch.all(expert_batch.past[:, -1] == 0)
    m.compute_losses(expert_batch)
    assert seen["last"].norm(dim=-1).mean() > 0.5  # ~2 m noise, not the constant (0, 0)


def test_gradient_clipping_is_per_network():
    big, small = torch.nn.Linear(3, 3), torch.nn.Linear(3, 3)
    for p in big.parameters():
        p.grad = torch.full_like(p, 100.0)
    for p in small.parameters():
        p.grad = torch.full_like(p, 0.01)
    before = [p.grad.clone() for p in small.parameters()]
    f = clip_per_network({"policy": big, "vae": small}, 10.0)
    assert f["policy"] < 0.1 and f["vae"] == 1.0
    # the small network's gradient is untouched (a joint norm would have scaled it too)
    for g, p in zip(before, small.parameters()):
        torch.testing.assert_close(p.grad, g)
    norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in big.parameters()]))
    assert float(norm) == pytest.approx(10.0, rel=1e-4)


def test_trainer_clips_each_network_and_logs_the_factors(tmp_path):
    import lightning.pytorch as pl

    from lasil_pyg.datamodules.pneuma import PneumaDataModule, make_toy_cache

    cache_dir = make_toy_cache(tmp_path / "c", n_train=2, n_test=1, n_vehicles=12,
                               n_total_steps=60)
    m = LASILModule(variant="lasil", **TINY)
    dm = PneumaDataModule(str(cache_dir), batch_size=2)
    trainer = pl.Trainer(max_steps=2, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, limit_val_batches=0,
                         gradient_clip_val=1e-3, default_root_dir=str(tmp_path))
    trainer.fit(m, dm)
    logged = trainer.callback_metrics
    assert float(logged["clip_factor/policy"]) < 1.0 and "clip_factor/vae" in logged
    assert any(k.startswith("diag/vae_err_m_t-") for k in logged)
    assert "diag/aug_displacement_m" in logged and "diag/policy_std_m_step10" in logged


def test_decoder_reads_the_past_mask(expert_batch):
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", **TINY)
    z = torch.zeros(expert_batch.num_nodes, 4)
    full = torch.ones_like(expert_batch.past_mask)
    short = full.clone()
    short[:, :5] = False
    a, _ = m.vae.decode(z, expert_batch, full)
    b, _ = m.vae.decode(z, expert_batch, short)
    assert not torch.allclose(a, b)


def test_augment_samples_the_decoder(expert_batch):
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", **TINY)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    sampled = m.vae.augment(expert_batch, generator=g())
    mean = m.vae.augment(expert_batch, generator=g(), sample_decoder=False)
    assert not torch.allclose(sampled, mean)


def test_reframe_recentres_on_the_augmented_current_position(expert_batch):
    """The policy's frame is centred on the augmented current position: the vehicle moves,
    and the recorded future is the target seen from there."""
    shift = torch.tensor([3.0, -1.0])
    aug = (expert_batch.past + shift) * expert_batch.past_mask.unsqueeze(-1)
    out = reframe(expert_batch, 0.0, past=aug)
    want = frame_to_world(aug[:, -1], expert_batch.origin, expert_batch.heading)
    torch.testing.assert_close(out.origin, want, atol=1e-3, rtol=0)
    torch.testing.assert_close(out.past[:, -1], torch.zeros_like(out.past[:, -1]),
                               atol=1e-3, rtol=0)
    # the recorded future, in world coordinates, is unchanged
    fm = expert_batch.future_mask
    torch.testing.assert_close(frame_to_world(out.future, out.origin, out.heading)[fm],
                               frame_to_world(expert_batch.future, expert_batch.origin,
                                              expert_batch.heading)[fm], atol=2e-3, rtol=0)
    old = reframe(expert_batch, 0.0, past=aug, recentre=False)
    torch.testing.assert_close(old.origin, expert_batch.origin, atol=1e-3, rtol=0)


def test_lasil_policy_input_is_displaced(expert_batch):
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", origin_noise_std=0.0, **TINY)
    x = m.policy_input(expert_batch)
    moved = (x.origin - expert_batch.origin).norm(dim=-1)
    assert moved.mean() > 0.05  # the origin follows the augmented current position
    bc = LASILModule(variant="bc", origin_noise_std=0.0, **TINY)
    assert torch.equal(bc.policy_input(expert_batch).origin, expert_batch.origin)


def test_simulator_scenes_carry_the_training_origin_noise():
    m = LASILModule(variant="lasil", origin_noise_std=2.0, **TINY)
    assert m.scene_cfg.origin_noise_std == 2.0  # what the simulator builds scenes with
    assert m.expert_scene_cfg.origin_noise_std == 0.0  # what the data module builds


def test_old_checkpoint_format_is_refused():
    m = LASILModule(variant="lasil", **TINY)
    ck = {"lasil_pyg": {"variant": "lasil", "feature_layout": m.layout.to_dict()},
          "hyper_parameters": dict(m.hparams)}
    with pytest.raises(ValueError, match="model format"):
        m.on_load_checkpoint(ck)


# ------------------------------------------------------------------ 5. scene size
@pytest.mark.parametrize("name", ["demo_lasil.yaml", "demo_bc.yaml", "demo_no_context.yaml"])
def test_demo_configs_train_on_whole_scenes(name):
    cfg = yaml.safe_load((Path(__file__).parents[1] / "configs" / name).read_text())
    assert cfg["data"]["crop_radius"] is None and cfg["data"]["max_agents"] is None


# ------------------------------------------------------------------ diagnostics
def test_rollout_gif_and_route_stats(toy, tmp_path):
    from lasil_pyg.callbacks.animation import write_rollout_gif
    from lasil_pyg.sim.policies import ConstantVelocityPolicy
    from lasil_pyg.sim.simulator import Simulator

    period, road = toy
    ro = Simulator(period, road, ConstantVelocityPolicy()).run(20, 12)
    st = ro.route_stats()
    assert len(ro.cross_track) == ro.counters["agent_steps"]
    assert 0 <= st["cross_track_p50"] <= st["cross_track_p90"] < 5.0
    path = write_rollout_gif(ro.pos, ro.recorded(period), tmp_path / "r.gif")
    assert path.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
