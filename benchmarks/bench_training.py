"""Training throughput of LASILModule on this machine, with and without learner rollouts.

For the demo config (width 128, scenes cropped to 60 m / 48 agents) and the paper config
(width 512, batches of 4 whole scenes of about 515 agents, the size of the authors' runs)
it measures, after a warm-up:

- samples/s (scenes per second) and s per 1,000 training steps, rollout callback off;
- the same with :class:`LearnerRolloutCallback` on at the paper schedule (refill every 50
  steps with 50 simulation steps), and the rollout's share of the training wall time;
- peak resident memory of the process (every measurement runs in a fresh process).

A *sample* is one scene (the authors' unit: their 3.3 samples/s are 4 scenes per 1.21 s
step). Paper-config scenes are whole toy-road scenes of ``--agents`` +- 10% vehicles (mean
about 515; steps with fewer vehicles are not drawn) and the learner rollouts start where the
road is that full, so the learner VAE term sees scenes of the same size. Wall and process CPU
time are both reported: the machine is shared, and the load average is printed.

Reference (the authors' implementation, 4 scenes of ~515 agents, width 512, 2 cores):
1.21 s per training step without its rollout (3.3 samples/s), 19.5 s with the rollout it runs
inside every step. Targets: >= 3x their samples/s at equal model size without the rollout,
rollout share < 20% at the paper schedule.

Data: an analytic straight-road cache (lasil_pyg.data.toy), sized so that a whole-network
scene holds about ``--agents`` vehicles. Usage::

    python benchmarks/bench_training.py                 # both configs
    python benchmarks/bench_training.py --only demo --steps 150
    python benchmarks/bench_training.py --only paper --precision bf16-mixed
    python benchmarks/bench_training.py --only paper --rollout off --count-flops

``--count-flops`` counts the matmul FLOPs of one untimed warm-up step (dense as ``2 m k n``,
the sparse CSR aggregation by its non-zeros) and measures this machine's sgemm rate at the
same thread count: dense FLOPs / sgemm rate is the step's floor, and the authors' step time
over that floor the highest ratio this machine allows.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing as mp
import os
import resource
import sys
import tempfile
import time

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from lasil_pyg.callbacks import LearnerRolloutCallback
from lasil_pyg.datamodules.pneuma import PneumaDataModule, active_counts, make_toy_cache
from lasil_pyg.models.lasil_module import LASILModule

AUTHORS_S_PER_STEP = 1.21
AUTHORS_SAMPLES_PER_S = 3.3
AUTHORS_S_PER_STEP_WITH_ROLLOUT = 19.5


class StepTimer(Callback):
    def __init__(self, warmup: int):
        self.warmup = warmup
        self.t0 = None
        self.t1 = None
        self.steps = 0
        self.agents = 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.warmup and self.t0 is None:
            self.t0 = time.perf_counter()
            self.c0 = time.process_time()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self.t0 is not None:
            self.steps += 1
            self.agents += int(batch.num_nodes)
            self.t1 = time.perf_counter()
            self.c1 = time.process_time()


class MatmulFlops(Callback):
    """Counts the matmul FLOPs of training step ``at_step`` (forward, backward and optimiser):
    dense ``mm`` / ``addmm`` / ``bmm`` as ``2 m k n``, a product with a sparse operand (the CSR
    aggregation) as ``2 nnz n``, a sampled product (its backward) as ``2 nnz k``. The step's
    floor on this machine is its dense FLOPs over the measured sgemm rate
    (:func:`sgemm_gflops`)."""

    def __init__(self, at_step: int):
        self.at_step = at_step
        self.dense = 0.0
        self.sparse = 0.0
        self._mode = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.at_step and self._mode is None:
            from torch.utils._python_dispatch import TorchDispatchMode

            counter = self

            class _Count(TorchDispatchMode):
                def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                    name = func.overloadpacket.__name__
                    if name == "sparse_sampled_addmm":  # SDDMM: one k-long dot per non-zero
                        counter.sparse += 2.0 * args[0]._nnz() * args[1].shape[-1]
                    elif name in ("mm", "addmm", "_sparse_addmm", "bmm"):
                        a, b = (args[1], args[2]) if name.endswith("addmm") else args[:2]
                        batch_n = a.shape[0] if name == "bmm" else 1
                        if a.layout != torch.strided:
                            counter.sparse += 2.0 * a._nnz() * b.shape[-1]
                        elif b.layout != torch.strided:
                            counter.sparse += 2.0 * b._nnz() * a.shape[-2]
                        else:
                            counter.dense += (2.0 * batch_n * a.shape[-2] * a.shape[-1]
                                              * b.shape[-1])
                    return func(*args, **(kwargs or {}))

            self._mode = _Count()
            self._mode.__enter__()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self._mode is not None and trainer.global_step == self.at_step + 1:
            self._mode.__exit__(None, None, None)


def sgemm_gflops(threads: int, m: int = 2048, k: int = 512, n: int = 512,
                 repeats: int = 50) -> float:
    """This machine's float32 matmul rate at ``threads`` torch threads, GFLOP/s ([m, k] x
    [k, n], the paper config's typical shape; best of three timed blocks)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(5):
        a @ b
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeats):
            a @ b
        best = min(best, (time.perf_counter() - t0) / repeats)
    return 2.0 * m * k * n / best / 1e9


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(cache: str, *, hidden: int, crop, max_agents, batch: int, steps: int, warmup: int,
        rollout: bool, rollout_every: int, rollout_steps: int, min_agents: int = 2,
        min_start_step: int | None = None, threads: int = 2, precision: str = "32-true",
        num_workers: int = 0, count_flops: bool = False) -> dict:
    torch.set_num_threads(threads)
    pl.seed_everything(0)
    m = LASILModule(variant="lasil", hidden=hidden, buffer_capacity=4 * rollout_steps)
    dm = PneumaDataModule(cache, batch_size=batch, crop_radius=crop, max_agents=max_agents,
                          val_max_scenes=1, min_agents=min_agents, num_workers=num_workers)
    timer = StepTimer(warmup)
    # the last warm-up step is counted (the counting mode slows it; it is not timed)
    flops = MatmulFlops(at_step=max(warmup - 1, 0)) if count_flops else None
    cbs: list = [timer] + ([flops] if flops is not None else [])
    roll = None
    if rollout:
        roll = LearnerRolloutCallback(every_n_steps=rollout_every, rollout_steps=rollout_steps,
                                      min_start_step=min_start_step)
        cbs.append(roll)
    else:
        # the learner term still needs a buffer: one rollout before timing, then none
        roll0 = LearnerRolloutCallback(every_n_steps=10**9, rollout_steps=rollout_steps,
                                       min_start_step=min_start_step)
        cbs.append(roll0)
    t = pl.Trainer(max_steps=warmup + steps, accelerator="cpu", logger=False,
                   enable_checkpointing=False, limit_val_batches=0, callbacks=cbs,
                   enable_progress_bar=False, enable_model_summary=False, precision=precision)
    t.fit(m, dm)
    wall = timer.t1 - timer.t0
    out = {"steps": timer.steps, "wall_s": wall, "s_per_step": wall / timer.steps,
           "cpu_s_per_step": (timer.c1 - timer.c0) / timer.steps,
           "samples_per_s": batch * timer.steps / wall,
           "agents_per_step": timer.agents / timer.steps, "peak_mb": peak_mb()}
    if flops is not None:  # its step ran under the counting mode: not a timed step
        out.update(dense_gflop=flops.dense / 1e9, sparse_gflop=flops.sparse / 1e9,
                   sgemm_gflops=sgemm_gflops(threads))
    if roll is not None:
        out["rollout_s"] = roll.rollout_seconds
        out["rollout_share"] = roll.share
        out["refills"] = roll.n_refills
    return out


def run_isolated(cache: str, **kwargs) -> dict:
    """:func:`run` in a fresh process (its own peak memory, no state left by earlier runs)."""
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        return ex.submit(run, cache, **kwargs).result()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["demo", "paper"], default=None)
    ap.add_argument("--steps", type=int, default=100, help="timed steps per measurement")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--agents", type=int, default=515, help="agents per whole scene (paper)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--precision", default="32-true",
                    help="Lightning precision (32-true, bf16-mixed)")
    ap.add_argument("--num-workers", type=int, default=0, help="data loader workers")
    ap.add_argument("--rollout", choices=["both", "off", "on"], default="both")
    ap.add_argument("--count-flops", action="store_true",
                    help="also count the matmul FLOPs of one (untimed warm-up) step and "
                         "measure the sgemm rate: the step's floor on this machine")
    args = ap.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="bench_training_")
    # 1 km toy road: vehicles enter uniformly over the first 660 steps and stay ~250 steps,
    # so the count ramps up for ~250 steps, then holds at about n_vehicles * 250 / 660
    cache = str(make_toy_cache(tmp, n_train=1, n_test=1, n_vehicles=int(args.agents * 2.5),
                               n_total_steps=700, length=1000.0, seed=0))
    from lasil_pyg.data.cache import Cache

    p = Cache(cache).period("toy0")
    counts = active_counts(p)
    full = int(0.9 * args.agents)
    ok = counts >= full
    plateau = int(np.argmax(ok))
    print(f"cache: {tmp}, active vehicles per step: median {int(np.median(counts))}, "
          f"max {counts.max()}; paper scenes: steps with >= {full} vehicles "
          f"(mean {counts[ok].mean():.0f}), rollouts from step {plateau}")
    print(f"torch {torch.__version__}, threads {args.threads}, precision {args.precision}, "
          f"loader workers {args.num_workers}, {os.cpu_count()} CPUs, load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}", flush=True)
    if args.count_flops and args.warmup < 1:
        ap.error("--count-flops needs --warmup >= 1 (the counted step is a warm-up step)")
    common = dict(threads=args.threads, precision=args.precision,
                  num_workers=args.num_workers, min_start_step=plateau,
                  count_flops=args.count_flops)
    configs = {
        "demo": dict(hidden=128, crop=60.0, max_agents=48, batch=4),
        "paper": dict(hidden=512, crop=None, max_agents=None, batch=4, min_agents=full),
    }
    rows = []
    for name, c in configs.items():
        if args.only and name != args.only:
            continue
        modes = {"both": (False, True), "off": (False,), "on": (True,)}[args.rollout]
        for rollout in modes:
            r = run_isolated(cache, **c, **common, steps=args.steps, warmup=args.warmup,
                             rollout=rollout, rollout_every=50, rollout_steps=50)
            r.update(config=name, rollout=rollout)
            rows.append(r)
            extra = (f", rollout {r['rollout_s']:.1f} s over {r['refills']} refills = "
                     f"{100 * r['rollout_share']:.1f}% of training" if rollout else "")
            print(f"{name:5s} rollout={'on ' if rollout else 'off'}: "
                  f"{r['samples_per_s']:.2f} samples/s, {1000 * r['s_per_step']:.0f} s/1000 steps "
                  f"(CPU {r['cpu_s_per_step']:.3f} s/step), {r['agents_per_step']:.0f} "
                  f"agents/step, peak {r['peak_mb']:.0f} MB{extra}; load "
                  f"{os.getloadavg()[0]:.2f}",
                  flush=True)
    for r in rows:
        if "dense_gflop" in r:
            floor = r["dense_gflop"] / r["sgemm_gflops"]
            print(f"{r['config']} rollout={'on ' if r['rollout'] else 'off'}: matmuls "
                  f"{r['dense_gflop']:.1f} dense GFLOP + {r['sparse_gflop']:.3f} sparse per "
                  f"step; sgemm {r['sgemm_gflops']:.0f} GFLOP/s at {args.threads} thread(s) -> "
                  f"the dense matmuls alone take >= {floor:.3f} s/step = "
                  f"{100 * floor / r['s_per_step']:.0f}% of the measured "
                  f"{r['s_per_step']:.3f} s/step"
                  + (f"; ceiling {AUTHORS_S_PER_STEP / floor:.2f}x the authors' step "
                     f"(target 3x = {AUTHORS_S_PER_STEP / 3:.3f} s/step)"
                     if r["config"] == "paper" else ""))
        if r["config"] == "paper" and not r["rollout"]:
            print(f"paper, no rollout: {r['samples_per_s'] / AUTHORS_SAMPLES_PER_S:.2f}x the "
                  f"authors' {AUTHORS_SAMPLES_PER_S} samples/s (target >= 3x); "
                  f"{r['s_per_step']:.3f} s/step vs {AUTHORS_S_PER_STEP}")
        off = next((o for o in rows if o["config"] == r["config"] and not o["rollout"]), None)
        if r["rollout"] and off is not None:
            per = r["rollout_s"] / max(1, r["refills"])
            steady = per / (50 * off["s_per_step"] + per)
            print(f"{r['config']}: {per:.2f} s per refill (50 sim steps); steady-state share at "
                  f"one refill per 50 steps = {100 * steady:.1f}%")
        if r["config"] == "paper" and r["rollout"]:
            print(f"paper, rollout every 50 steps x 50 sim steps: {r['s_per_step']:.3f} s/step "
                  f"(authors {AUTHORS_S_PER_STEP_WITH_ROLLOUT} s with a rollout every step), "
                  f"rollout share {100 * r['rollout_share']:.1f}% (target < 20%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
