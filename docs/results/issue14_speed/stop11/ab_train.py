"""Eleventh stop A/B: the paper-size training step with EGATConv's training path of an earlier
commit and of the working tree, alternated step by step in one Lightning run.

The earlier ``models/egat_conv.py`` is read with ``git show REV:models/egat_conv.py`` and its
``forward`` and ``_fused_aggregate`` are swapped onto the current class on even steps (the
rest of the layer, which the training path does not reach, is the current one). Data: the
analytic straight-road cache of ``benchmarks/bench_training.py`` (4 whole scenes of ~515
vehicles, learner buffer filled once), width 512, 2 torch threads, fp32.

Usage (from the repository root): ``python docs/results/issue14_speed/stop11/ab_train.py
REV STEPS``.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
import types

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

import lasil_pyg.models.egat_conv as current
from lasil_pyg.callbacks import LearnerRolloutCallback
from lasil_pyg.data.cache import Cache
from lasil_pyg.datamodules.pneuma import PneumaDataModule, active_counts, make_toy_cache
from lasil_pyg.models.lasil_module import LASILModule

WARMUP = 4
SWAPPED = ("forward", "_fused_aggregate")


def earlier_methods(rev: str) -> dict:
    src = subprocess.check_output(["git", "show", f"{rev}:models/egat_conv.py"]).decode()
    module = types.ModuleType("egat_conv_" + rev)
    exec(compile(src, f"{rev}:models/egat_conv.py", "exec"), module.__dict__)
    return {n: module.EGATConv.__dict__[n] for n in SWAPPED}


class Alternate(Callback):
    """Even steps: the earlier methods; odd steps: the current ones; wall time per step."""

    def __init__(self, earlier: dict):
        self.variants = {"earlier": earlier,
                         "current": {n: current.EGATConv.__dict__[n] for n in SWAPPED}}
        self.times: dict[str, list[float]] = {"earlier": [], "current": []}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.which = "earlier" if trainer.global_step % 2 == 0 else "current"
        for name, fn in self.variants[self.which].items():
            setattr(current.EGATConv, name, fn)
        self.t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step > WARMUP:
            self.times[self.which].append(time.perf_counter() - self.t0)


def main(rev: str, steps: int) -> None:
    torch.set_num_threads(2)
    tmp = tempfile.mkdtemp(prefix="ab_train_")
    cache = str(make_toy_cache(tmp, n_train=1, n_test=1, n_vehicles=int(515 * 2.5),
                               n_total_steps=700, length=1000.0, seed=0))
    counts = active_counts(Cache(cache).period("toy0"))
    full = int(0.9 * 515)
    plateau = int(np.argmax(counts >= full))
    pl.seed_everything(0)
    ab = Alternate(earlier_methods(rev))
    model = LASILModule(variant="lasil", hidden=512, buffer_capacity=200)
    data = PneumaDataModule(cache, batch_size=4, crop_radius=None, max_agents=None,
                            val_max_scenes=1, min_agents=full)
    refill_once = LearnerRolloutCallback(every_n_steps=10**9, rollout_steps=50,
                                         min_start_step=plateau)
    trainer = pl.Trainer(max_steps=WARMUP + steps, accelerator="cpu", logger=False,
                         enable_checkpointing=False, limit_val_batches=0,
                         callbacks=[refill_once, ab], enable_progress_bar=False,
                         enable_model_summary=False)
    trainer.fit(model, data)
    e, c = np.array(ab.times["earlier"]), np.array(ab.times["current"])
    print(f"{rev} median {np.median(e):.3f} s/step ({len(e)} steps, {e.min():.3f}-{e.max():.3f}); "
          f"working tree median {np.median(c):.3f} s/step ({len(c)} steps, "
          f"{c.min():.3f}-{c.max():.3f}); {rev} / working tree = {np.median(e) / np.median(c):.3f}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
