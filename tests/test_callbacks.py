"""Rollout, closed-loop validation and figure callbacks; resume; DDP with 2 CPU processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint

from lasil_pyg.callbacks import (
    ClosedLoopValidationCallback,
    LearnerRolloutCallback,
    TrajectoryFigureCallback,
)
from lasil_pyg.callbacks.rollout import rollout_seed
from lasil_pyg.datamodules.pneuma import PneumaDataModule, make_toy_cache
from lasil_pyg.models.lasil_module import LASILModule

TINY = dict(hidden=16, buffer_capacity=100, learner_batch_size=2)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return make_toy_cache(tmp_path_factory.mktemp("cache"), n_train=2, n_test=1, n_vehicles=16,
                          n_total_steps=90)


def _dm(cache_dir):
    return PneumaDataModule(str(cache_dir), batch_size=2, crop_radius=30.0, max_agents=8,
                            val_max_scenes=2)


def _trainer(tmp_path, steps, callbacks, **kw):
    kw.setdefault("limit_val_batches", 0)
    return pl.Trainer(max_steps=steps, accelerator="cpu", logger=False, callbacks=callbacks,
                      enable_progress_bar=False, enable_model_summary=False,
                      default_root_dir=str(tmp_path), **kw)


class RankReport(Callback):
    """Test helper: each rank writes its buffer state at the end of training."""

    def on_train_end(self, trainer, pl_module):
        out = Path(os.environ["LASIL_RANK_REPORT_DIR"])
        out.mkdir(parents=True, exist_ok=True)
        roll = [c for c in trainer.callbacks if isinstance(c, LearnerRolloutCallback)]
        scene0 = pl_module.learner_buffer._scenes[0] if len(pl_module.learner_buffer) else None
        (out / f"rank{trainer.global_rank}.json").write_text(json.dumps({
            "world": trainer.world_size, "step": trainer.global_step,
            "buffer": len(pl_module.learner_buffer),
            "refills": roll[0].n_refills if roll else 0,
            "first_past": None if scene0 is None else float(scene0.past.sum())}))


def test_rollout_seed_distinct():
    seeds = {rollout_seed(0, r, s) for r in range(2) for s in range(0, 200, 50)}
    assert len(seeds) == 8 and all(0 <= s < 2**63 for s in seeds)


def test_rollout_callback_fills_buffer(cache_dir, tmp_path):
    pl.seed_everything(0)
    m = LASILModule(variant="lasil", **TINY)
    cb = LearnerRolloutCallback(every_n_steps=2, rollout_steps=6)
    t = _trainer(tmp_path, 5, [cb])
    t.fit(m, _dm(cache_dir))
    assert cb.n_refills == 3  # steps 0, 2, 4
    assert m.learner_buffer.n_fills == 3
    assert 0 < len(m.learner_buffer) <= 6  # emptied and refilled: one rollout's scenes
    s = m.learner_buffer._scenes[0]
    assert s.past.shape[1:] == (10, 2) and s.ctx.shape[1] == 104
    assert 0 < cb.share < 1 and cb.rollout_seconds > 0
    assert t.callback_metrics["train/learner_term"] == 1.0
    assert "rollout/seconds" in t.callback_metrics
    assert m.training  # the rollout ran in eval mode and restored train mode


def test_rollout_callback_skips_bc(cache_dir, tmp_path):
    m = LASILModule(variant="bc", **TINY)
    cb = LearnerRolloutCallback(every_n_steps=1, rollout_steps=3)
    _trainer(tmp_path, 2, [cb]).fit(m, _dm(cache_dir))
    assert cb.n_refills == 0 and len(m.learner_buffer) == 0


def test_validation_and_figure_callbacks(cache_dir, tmp_path):
    pl.seed_everything(0)
    m = LASILModule(variant="lasil", **TINY)
    val = ClosedLoopValidationCallback(rollout_steps=5, max_periods=1)
    fig = TrajectoryFigureCallback(every_n_validations=1, n_vehicles=2, n_augment=2)
    t = _trainer(tmp_path, 2, [val, fig], limit_val_batches=1, val_check_interval=2,
                 num_sanity_val_steps=0)
    t.fit(m, _dm(cache_dir))
    for k in ("val_closed/pos_rmse", "val_closed/vel_rmse", "val_closed/offroad_rate",
              "val/policy_nll"):
        assert k in t.callback_metrics and torch.isfinite(t.callback_metrics[k]), k
    assert fig.paths and fig.paths[0].is_file() and fig.paths[0].suffix == ".png"
    assert fig.paths[0].stat().st_size > 1000


def _adam_step(trainer) -> int:
    state = trainer.optimizers[0].state
    return int(next(iter(state.values()))["step"])


class _AtStart(Callback):
    def on_train_start(self, trainer, pl_module):
        self.step = trainer.global_step
        self.buffer = len(pl_module.learner_buffer)
        self.past = float(pl_module.learner_buffer._scenes[0].past.sum())


def test_resume_from_last_checkpoint(cache_dir, tmp_path):
    ckdir = tmp_path / "ck"
    pl.seed_everything(0)
    m = LASILModule(variant="lasil", **TINY)
    roll = LearnerRolloutCallback(every_n_steps=3, rollout_steps=4)
    ck = ModelCheckpoint(dirpath=ckdir, save_last=True, every_n_train_steps=4)
    t = _trainer(tmp_path, 4, [roll, ck])
    t.fit(m, _dm(cache_dir))  # "killed" after step 4
    past_before = float(m.learner_buffer._scenes[0].past.sum())
    assert (ckdir / "last.ckpt").is_file() and roll.n_refills == 2  # steps 0 and 3

    pl.seed_everything(0)
    m2 = LASILModule(variant="lasil", **TINY)
    roll2 = LearnerRolloutCallback(every_n_steps=3, rollout_steps=4)
    start = _AtStart()
    ck2 = ModelCheckpoint(dirpath=ckdir, save_last=True, every_n_train_steps=4)
    t2 = _trainer(tmp_path, 8, [roll2, ck2, start])
    t2.fit(m2, _dm(cache_dir), ckpt_path="last")
    assert start.step == 4  # continued, not restarted
    assert start.buffer == len(m.learner_buffer) and start.past == past_before  # same buffer
    assert t2.global_step == 8 and _adam_step(t2) == 8  # optimiser state carried over
    assert roll2.n_refills == 3  # restored count (2) + the refill at step 6


@pytest.mark.slow
def test_same_seed_same_first_100_losses_with_rollouts(cache_dir, tmp_path):
    class Rec(Callback):
        def __init__(self):
            self.losses = []

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.losses.append(float(outputs["loss"]))

    def run():
        pl.seed_everything(3, workers=True)
        m = LASILModule(variant="lasil", **TINY)
        rec = Rec()
        _trainer(tmp_path, 100, [LearnerRolloutCallback(every_n_steps=50, rollout_steps=5),
                                 rec], enable_checkpointing=False).fit(m, _dm(cache_dir))
        return rec.losses

    a, b = run(), run()
    assert len(a) == 100 and a == b


@pytest.mark.slow
def test_ddp_two_cpu_processes_fill_buffers(cache_dir, tmp_path):
    """`lasil-pyg fit ... --trainer.strategy ddp --trainer.devices 2` on gloo."""
    report = tmp_path / "report"
    env = {**os.environ, "LASIL_RANK_REPORT_DIR": str(report), "WANDB_MODE": "offline",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent),
                                          os.environ.get("PYTHONPATH", "")])}
    cfg = Path(__file__).parents[1] / "configs" / "demo_lasil.yaml"
    cmd = [sys.executable, "-m", "lasil_pyg", "fit", "--config", str(cfg),
           "--data.cache_dir", str(cache_dir), "--data.crop_radius", "30",
           "--data.max_agents", "8", "--data.batch_size", "2", "--model.hidden", "16",
           "--trainer.max_steps", "4", "--trainer.limit_val_batches", "0",
           "--trainer.strategy", "ddp", "--trainer.devices", "2",
           "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false",
           "--trainer.callbacks+=test_callbacks.RankReport",
           "--run_root", str(tmp_path / "runs"), "--trainer.logger", "CSVLogger"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reps = [json.loads((report / f"rank{r}.json").read_text()) for r in range(2)]
    for r in reps:
        assert r["world"] == 2 and r["step"] == 4
        assert r["buffer"] > 0 and r["refills"] >= 1
    assert reps[0]["first_past"] != reps[1]["first_past"]  # distinct seeds per rank
    assert (tmp_path / "runs" / "demo_lasil" / "checkpoints" / "last.ckpt").is_file()
