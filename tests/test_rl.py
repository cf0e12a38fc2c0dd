"""RL baselines: reward terms, per-agent GAE, discriminator loss (hand-computed numbers),
episode collection on the toy road, and the IPPO module's training and checkpoints."""

from __future__ import annotations

import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from lasil_pyg.rl import (
    RewardWeights,
    RolloutBuffer,
    agent_gae,
    discriminator_loss,
    displacement_reward,
    gail_reward,
    offroad_reward,
    terminal_reward,
)

TINY = dict(hidden=16, minibatch_scenes=4)


# ------------------------------------------------------------------ reward terms
def test_reward_terms_hand_computed():
    pos = torch.tensor([[3.0, 4.0], [1.0, 1.0]])
    rec = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    torch.testing.assert_close(displacement_reward(pos, rec, 0.01), torch.tensor([-0.05, 0.0]))
    torch.testing.assert_close(offroad_reward(torch.tensor([True, False]), 1.0),
                               torch.tensor([-1.0, 0.0]))
    torch.testing.assert_close(terminal_reward(torch.tensor([False, True]), 0.01),
                               torch.tensor([0.0, 0.01]))
    # -log(1 - sigmoid(x)): x = 0 -> log 2; x = 2 -> log(1 + e^2)
    torch.testing.assert_close(gail_reward(torch.tensor([0.0, 2.0])),
                               torch.tensor([math.log(2.0), math.log(1 + math.e ** 2)]))
    with pytest.raises(ValueError, match="offroad"):
        RewardWeights(offroad=-1.0)
    assert RewardWeights(gail=1.0).uses_discriminator and not RewardWeights().uses_discriminator


def test_discriminator_loss_hand_computed():
    loss, acc = discriminator_loss(torch.tensor([0.0]), torch.tensor([0.0]))
    assert loss.item() == pytest.approx(2 * math.log(2.0))
    # expert logit 2 (label 1): log(1 + e^-2); learner logit -1 (label 0): log(1 + e^-1)
    loss, acc = discriminator_loss(torch.tensor([2.0]), torch.tensor([-1.0]))
    assert loss.item() == pytest.approx(math.log1p(math.exp(-2)) + math.log1p(math.exp(-1)))
    assert acc["accuracy"].item() == 1.0
    # each side is a mean: 3 identical expert pairs weigh as much as one
    loss3, _ = discriminator_loss(torch.tensor([2.0, 2.0, 2.0]), torch.tensor([-1.0]))
    assert loss3.item() == pytest.approx(loss.item())
    loss, acc = discriminator_loss(torch.tensor([-1.0, 1.0]), torch.tensor([]))
    assert acc["acc_expert"].item() == 0.5 and math.isfinite(loss.item())


# ------------------------------------------------------------------ advantages
def test_agent_gae_hand_episode():
    """Three vehicles, three steps, gamma 0.9, lambda 0.5:
    0 acts at every step and is cut at the end (bootstrap 3.0), 1 acts twice and is removed
    after its second step (terminal), 2 enters at step 1 and is cut at the end."""
    junk = 99.0
    reward = torch.tensor([[1.0, 0.0, 2.0], [0.5, -1.0, junk], [junk, 1.0, 1.0]])
    value = torch.tensor([[0.5, 1.0, 1.5], [2.0, 1.0, junk], [junk, 0.0, 0.0]])
    next_value = torch.tensor([[1.0, 1.5, 3.0], [1.0, junk, junk], [junk, 0.0, 2.0]])
    acted = torch.tensor([[True, True, True], [True, True, False], [False, True, True]])
    terminated = torch.tensor([[False, False, False], [False, True, False],
                               [False, False, False]])
    adv, target = agent_gae(reward, value, next_value, acted, terminated, gamma=0.9, lmbda=0.5)
    # vehicle 0: d2 = 2 + .9*3 - 1.5 = 3.2; d1 = .9*1.5 - 1 = .35; d0 = 1 + .9 - .5 = 1.4
    a0 = [1.4 + 0.45 * (0.35 + 0.45 * 3.2), 0.35 + 0.45 * 3.2, 3.2]
    # vehicle 1: d1 = -1 - 1 = -2 (terminal: no bootstrap); d0 = .5 + .9*1 - 2 = -.6
    a1 = [-0.6 + 0.45 * -2.0, -2.0, 0.0]
    # vehicle 2: d2 = 1 + .9*2 - 0 = 2.8; d1 = 1 + 0 - 0 = 1
    a2 = [0.0, 1.0 + 0.45 * 2.8, 2.8]
    expected = torch.tensor([a0, a1, a2])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(target, torch.where(acted, expected + value, torch.zeros(())))


def test_agent_gae_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"\[V, T\]"):
        agent_gae(torch.zeros(2, 3), torch.zeros(2, 2), torch.zeros(2, 3),
                  torch.ones(2, 3, dtype=torch.bool), torch.zeros(2, 3, dtype=torch.bool))


def test_rollout_buffer_checks_and_samples():
    from torch_geometric.data import Data

    buf = RolloutBuffer()
    with pytest.raises(RuntimeError, match="empty"):
        buf.sample(2)
    with pytest.raises(ValueError, match="lacks"):
        buf.replace([Data(num_nodes=2)])
    scenes = [Data(x=torch.zeros(n, 1), action=torch.zeros(n, 2), log_prob=torch.zeros(n),
                   advantage=torch.zeros(n), value_target=torch.zeros(n), value=torch.zeros(n),
                   num_nodes=n) for n in (3, 0, 4)]
    buf.replace(scenes)
    assert len(buf) == 2 and buf.n_transitions == 7  # the empty scene is not kept
    assert buf.sample(5).num_nodes == 7


# ------------------------------------------------------------------ episodes
def _log_replay(module, period, start):
    """Make the module's policy drive every vehicle to its recorded next position."""
    from lasil_pyg.scene import world_to_frame

    calls = {"k": 0}
    inner = module.action_distribution

    def action_distribution(scene):
        loc, tril, mean, full = inner(scene)
        step = start + calls["k"]
        calls["k"] += 1
        idx, _ = period.point_index(scene.agent.numpy(), np.array([step + 1]))
        nxt = torch.as_tensor(period.pos[idx[:, 0]], dtype=torch.float32)
        target = world_to_frame(nxt, scene.origin, scene.heading)
        tiny = torch.eye(2).expand(len(target), 2, 2) * 1e-4
        return target, tiny, mean, full

    module.action_distribution = action_distribution


def test_collect_episode_rewards_and_terminal_once(toy):
    from lasil_pyg.callbacks.rl_rollout import collect_episode
    from lasil_pyg.models.rl_module import RLModule

    period, road = toy
    m = RLModule(variant="marl", **TINY)
    start, n = 100, 50  # several vehicles end their recording in this window
    _log_replay(m, period, start)
    scenes, st = collect_episode(m, period, road, start, n, seed=0)
    assert len(scenes) == n
    # following the recording: almost no displacement penalty, on the road
    assert -1e-3 < st["reward_displacement"] <= 0.0
    assert st["offroad_share"] == 0.0
    # vehicles that reach their goal get the terminal reward exactly once each
    n_goal = round(st["goal_share"] * st["agents"])
    assert n_goal > 0
    assert st["reward_terminal"] * st["transitions"] == pytest.approx(0.01 * n_goal)
    for s in scenes:
        assert s.action.shape == (s.num_nodes, 2) and torch.isfinite(s.advantage).all()
        torch.testing.assert_close(s.value_target, s.advantage + s.value)


def test_collect_episode_is_reproducible_and_penalises_straying(toy):
    from lasil_pyg.callbacks.rl_rollout import collect_episode
    from lasil_pyg.models.rl_module import RLModule

    period, road = toy
    torch.manual_seed(0)
    m = RLModule(variant="rail", **TINY)
    a, st_a = collect_episode(m, period, road, 30, 6, seed=4)
    b, st_b = collect_episode(m, period, road, 30, 6, seed=4)
    assert st_a == st_b
    torch.testing.assert_close(a[3].action, b[3].action)
    # an untrained policy strays: the displacement penalty is strictly negative and the
    # GAIL term of RAIL is positive
    assert st_a["reward_displacement"] < 0 and st_a["reward_gail"] > 0


# ------------------------------------------------------------------ module
def test_ppo_update_raises_the_probability_of_advantaged_actions(toy):
    """A small gradient step on ClipPPOLoss (ratio 1, so no clipping) increases the
    advantage-weighted log-probability of the taken actions (first order: the surrogate's
    gradient is -mean(A grad log pi))."""
    from torch_geometric.data import Batch

    from lasil_pyg.callbacks.rl_rollout import collect_episode
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.models.rl_module import RLModule

    period, road = toy
    torch.manual_seed(1)
    m = RLModule(variant="marl", entropy_coeff=0.0, critic_coeff=0.0, **TINY)
    scenes, _ = collect_episode(m, period, road, 30, 4, seed=0)
    batch = Batch.from_data_list(scenes)
    batch.advantage = torch.where(torch.arange(batch.num_nodes) % 2 == 0, 1.0, -1.0)

    def logp():
        loc, tril, _, _ = m.action_distribution(batch)
        return GaussianPolicy.log_prob(loc, tril, batch.action)

    before = logp().detach()
    opt = torch.optim.SGD(m.parameters(), lr=1e-4)
    losses = m.compute_losses(batch, batch)
    opt.zero_grad()
    losses["loss"].backward()
    opt.step()
    change = logp().detach() - before
    assert float((batch.advantage * change).sum()) > 0
    assert float(change.abs().max()) > 0
    assert {"ppo/loss_objective", "ppo/kl_approx", "ppo/entropy"} <= set(losses)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    from lasil_pyg.datamodules.pneuma import make_toy_cache

    return make_toy_cache(tmp_path_factory.mktemp("rl_cache"), n_train=2, n_test=1,
                          n_vehicles=16, n_total_steps=90)


def _fit(module, cache_dir, root, steps, ckpt_path=None):
    from lightning.pytorch.callbacks import ModelCheckpoint

    from lasil_pyg.callbacks import OnPolicyRolloutCallback
    from lasil_pyg.datamodules.pneuma import PneumaDataModule

    cb = OnPolicyRolloutCallback(every_n_steps=3, episode_steps=6, n_episodes=1)
    ck = ModelCheckpoint(dirpath=str(root / "checkpoints"), save_last=True, every_n_train_steps=2)
    dm = PneumaDataModule(str(cache_dir), batch_size=2, crop_radius=30.0, max_agents=8,
                          val_max_scenes=2)
    t = pl.Trainer(max_steps=steps, accelerator="cpu", logger=False, callbacks=[cb, ck],
                   enable_progress_bar=False, enable_model_summary=False, limit_val_batches=1,
                   val_check_interval=3, check_val_every_n_epoch=None,
                   default_root_dir=str(root))
    t.fit(module, dm, ckpt_path=ckpt_path, weights_only=True if ckpt_path else None)
    return t, cb


@pytest.mark.parametrize("variant", ["marl", "marl_bc", "ps_gail", "rail"])
def test_rl_variants_train_and_log(variant, cache_dir, tmp_path):
    from lasil_pyg.models.rl_module import RLModule

    pl.seed_everything(0)
    t, cb = _fit(RLModule(variant=variant, **TINY), cache_dir, tmp_path, 4)
    got = set(t.callback_metrics)
    assert {"train/ppo/loss_objective", "train/ppo/kl_approx", "train/ppo/entropy",
            "rollout/return", "rollout/reward_displacement", "rollout/episode_length",
            "rollout/offroad_share", "val/policy_nll"} <= got
    assert cb.n_collections == 2  # steps 0 and 3
    assert ("train/bc_nll" in got) == (variant == "marl_bc")
    assert ("train/disc/accuracy" in got) == (variant in ("ps_gail", "rail"))


def test_rl_resume_and_checkpoint_refusals(cache_dir, tmp_path, toy):
    from lasil_pyg.checkpoints import load_policy_module
    from lasil_pyg.evaluate import paper_methods
    from lasil_pyg.models.rl_module import RLModule

    pl.seed_everything(0)
    _fit(RLModule(variant="rail", **TINY), cache_dir, tmp_path, 4)
    last = tmp_path / "checkpoints" / "last.ckpt"
    assert last.is_file()
    # a killed run resumes from its last checkpoint and continues counting
    t, cb = _fit(RLModule(variant="rail", **TINY), cache_dir, tmp_path, 6, ckpt_path=str(last))
    assert t.global_step == 6 and cb.n_collections >= 2
    loaded = load_policy_module(last)
    assert isinstance(loaded, RLModule) and loaded.variant == "rail"
    assert not loaded.sim_cfg.project and not loaded.sim_cfg.lqr
    # the paper's row, scored like every method (here one short rollout on the toy road)
    period, road = toy
    rows = paper_methods(road, rl={"rail": last})
    assert list(rows) == ["RAIL"]
    assert rows["RAIL"](period, 30, 5, 0).n_steps == 6
    with pytest.raises(ValueError, match="expected variant 'marl'"):
        paper_methods(road, rl={"marl": last})
    with pytest.raises(ValueError, match="variant 'rail'"):
        _fit(RLModule(variant="marl", **TINY), cache_dir, tmp_path / "other", 6,
             ckpt_path=str(last))


@pytest.mark.slow
def test_rl_configs_fit_and_resume_through_the_cli(cache_dir, tmp_path):
    """`lasil-pyg fit --config configs/<variant>.yaml` (CPU overlay stacked) trains, logs the
    PPO / rollout / discriminator metrics to the CSV logger, and a stopped run resumes from
    its last checkpoint."""
    import csv

    from lasil_pyg.configs import config_path
    from lasil_pyg.train_cli import main

    variant = "rail"  # the other variants differ in loss terms, tested through the API above
    args = ["fit", "--config", str(config_path(f"{variant}.yaml")), "--config",
            str(config_path("demo_rl.yaml")), "--data.cache_dir", str(cache_dir),
            "--data.crop_radius", "30", "--data.max_agents", "8", "--data.batch_size", "2",
            "--model.init_args.hidden", "16", "--trainer.logger", "CSVLogger",
            "--trainer.enable_progress_bar", "false", "--trainer.limit_val_batches", "1",
            "--trainer.val_check_interval", "2", "--trainer.log_every_n_steps", "1",
            "--run_root", str(tmp_path), "--run_name", "rl"]
    assert main([*args, "--trainer.max_steps", "4"]) == 0
    last = tmp_path / "rl" / "checkpoints" / "last.ckpt"
    assert last.is_file()
    assert main([*args, "--trainer.max_steps", "6", "--ckpt_path", "last"]) == 0
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 6
    rows = [r for f in sorted((tmp_path / "rl").rglob("metrics.csv"))
            for r in csv.DictReader(f.open())]
    logged = {k for r in rows for k, v in r.items() if v}
    assert {"rollout/return", "rollout/episode_length", "train/ppo/kl_approx",
            "train/ppo/entropy", "val/policy_nll"} <= logged
    assert {"train/disc/accuracy", "rollout/reward_gail", "rollout/reward_offroad"} <= logged


def test_rl_module_refuses_a_data_module_with_other_scene_settings(cache_dir, tmp_path):
    from lasil_pyg.models.rl_module import RLModule

    with pytest.raises(ValueError, match="n_past: data 10 vs model 8"):
        _fit(RLModule(variant="marl", n_past=8, **TINY), cache_dir, tmp_path, 2)


class RLRankReport(pl.Callback):
    """Test helper: each DDP rank writes its on-policy buffer state at the end of training."""

    def on_train_end(self, trainer, pl_module):
        import json
        import os
        from pathlib import Path

        out = Path(os.environ["LASIL_RANK_REPORT_DIR"])
        out.mkdir(parents=True, exist_ok=True)
        first = pl_module.rollouts.scenes[0] if len(pl_module.rollouts) else None
        (out / f"rank{trainer.global_rank}.json").write_text(json.dumps({
            "world": trainer.world_size, "step": trainer.global_step,
            "fills": pl_module.rollouts.n_fills,
            "first_action": None if first is None else float(first.action.sum())}))


@pytest.mark.slow
def test_rl_ddp_two_cpu_processes(cache_dir, tmp_path):
    """`lasil-pyg fit --config configs/marl.yaml ... --trainer.strategy ddp --trainer.devices 2`
    on gloo: both ranks collect their own episodes (distinct seeds) and train in step."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    from lasil_pyg.configs import config_path

    report = tmp_path / "report"
    env = {**os.environ, "LASIL_RANK_REPORT_DIR": str(report), "WANDB_MODE": "offline",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent),
                                          os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "lasil_pyg", "fit", "--config", str(config_path("marl.yaml")),
           "--config", str(config_path("demo_rl.yaml")), "--data.cache_dir", str(cache_dir),
           "--data.crop_radius", "30", "--data.max_agents", "8", "--data.batch_size", "2",
           "--model.init_args.hidden", "16", "--trainer.max_steps", "4",
           "--trainer.limit_val_batches", "0", "--trainer.strategy", "ddp",
           "--trainer.devices", "2", "--trainer.accelerator", "cpu",
           "--trainer.enable_progress_bar", "false",
           "--trainer.callbacks+=test_rl.RLRankReport",
           "--run_root", str(tmp_path / "runs"), "--trainer.logger", "CSVLogger"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reps = [json.loads((report / f"rank{r}.json").read_text()) for r in range(2)]
    for r in reps:
        assert r["world"] == 2 and r["step"] == 4 and r["fills"] >= 1
    assert reps[0]["first_action"] != reps[1]["first_action"]  # distinct seeds per rank
    assert (tmp_path / "runs" / "demo_rl" / "checkpoints" / "last.ckpt").is_file()
