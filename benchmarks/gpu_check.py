"""Prepared device check: simulator at 1k / 5k / 20k agents, a paper-size training step and
a short fit, on one device, with a table of figures (under 5 minutes on one GPU).

Everything is built here, in memory or in a temporary folder: no ``../shared`` data, no SUMO.

1. **Simulator.** ``N`` vehicles on a straight multi-lane road (20 m apart, 150 per lane, the
   stand-in used by ``benchmarks/bench_sim.py``), all present from the first step, driven by
   a freshly initialised :class:`~lasil_pyg.models.policy.GaussianPolicy` (``--sim-hidden``)
   with the full post-processing (sampling, route-corridor projection, LQR). After
   ``--sim-warmup`` steps, ``--sim-steps`` steps are timed: ms per step, agent-steps/s and
   the simulator's own per-stage split (scene, neighbours, policy, projection, lqr,
   bookkeeping).
2. **Paper-size training step.** :class:`~lasil_pyg.models.lasil_module.LASILModule`
   (``lasil``, hidden 512) on batches of 4 whole scenes of about ``--train-agents`` vehicles
   (toy straight-road cache, as in ``benchmarks/bench_training.py``), learner rollouts off
   after one filling rollout; s per step and samples (scenes) per second.
3. **Short fit.** The demo-size module (hidden 128) fitted for ``--fit-steps`` steps on a small
   toy cache with learner rollouts every 10 steps: wall time, steps/s, first and last loss.

Device-agnostic: ``--device`` defaults to ``cuda`` when available; ``--device cpu --quick``
runs tiny sizes in well under a minute (what ``tests/test_gpu_check.py`` runs)::

    python benchmarks/gpu_check.py                       # on a CUDA machine
    python benchmarks/gpu_check.py --device cpu --quick  # smoke test anywhere
    python benchmarks/gpu_check.py --json /tmp/gpu_check.json

GPU timings synchronise the device before reading the clock (the simulator's stage timer
does too on CUDA). Peak device memory is ``torch.cuda.max_memory_allocated`` per section.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

N_HIST = 10  # recorded steps before the simulation starts (the policy's past)


# ------------------------------------------------------------------------ helpers

def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def _peak_mb(device: torch.device) -> float | None:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return None


def device_info(device: torch.device) -> dict:
    """What ran the check: torch, device name, memory, CPU count, load."""
    info = {"torch": torch.__version__, "python": platform.python_version(),
            "device": str(device), "cpus": os.cpu_count(),
            "load": [round(v, 2) for v in os.getloadavg()],
            "torch_threads": torch.get_num_threads()}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(gpu=p.name, gpu_mem_gb=round(p.total_memory / 2**30, 1),
                    capability=f"{p.major}.{p.minor}", cuda=torch.version.cuda)
    return info


# --------------------------------------------------------------------- simulator

def straight_period(n: int, n_total: int, speed: float = 8.0, seed: int = 0):
    """``n`` vehicles on a straight road, all present from step 0, and the road surface.

    Lanes 3.5 m apart, 150 vehicles per lane 20 m apart (+-3 m), each with ``N_HIST``
    recorded steps at ``speed`` and a straight route 200 m past the end of the run. Built
    with array operations (20,000 vehicles in about a second).
    """
    from lasil_pyg.data.cache import PeriodData
    from lasil_pyg.data.toy import StraightRoad
    from lasil_pyg.roads.schedule import LightSchedule

    rng = np.random.default_rng(seed)
    per_lane = 150
    lanes = math.ceil(n / per_lane)
    lane = np.arange(n) % lanes
    slot = np.arange(n) // lanes
    x0 = 50.0 + 20.0 * slot + rng.uniform(-3.0, 3.0, n)
    y = (lane - (lanes - 1) / 2) * 3.5
    dx = speed * 0.4
    k = np.arange(n_total) - (N_HIST - 1)
    xs = x0[:, None] + dx * k[None, :]  # [n, n_total]: recorded positions
    pos = np.stack([xs, np.broadcast_to(y[:, None], xs.shape)], axis=-1).reshape(-1, 2)
    horizon = int(n_total * dx + 200.0)
    rx = xs[:, :1] + np.arange(horizon)[None, :]  # 1 m route points from the first position
    route = np.stack([rx, np.broadcast_to(y[:, None], rx.shape)], axis=-1).reshape(-1, 2)
    # route progress of every recorded point: index of the route point at or behind it
    prog = np.floor(xs - xs[:, :1]).astype(np.int32).reshape(-1)
    period = PeriodData(
        period_id="gpu_check", n_total_steps=n_total,
        track_id=np.arange(1, n + 1, dtype=np.int64),
        vtype=rng.integers(0, 6, n).astype(np.int8),
        first_step=np.zeros(n, np.int32), n_steps=np.full(n, n_total, np.int32),
        offset=(np.arange(n) * n_total).astype(np.int64), pos=pos.astype(np.float32),
        speed=np.full(len(pos), speed, np.float32), edge=np.zeros(len(pos), np.int32),
        prog=prog, route_offset=(np.arange(n + 1) * horizon).astype(np.int64),
        route_xy=route.astype(np.float32), route_width=np.full(len(route), 3.2, np.float32),
        route_edge=np.zeros(len(route), np.int32),
        lights=LightSchedule(cycle=[90.0], green_start=[0.0], green_duration=[45.0]))
    period.validate()
    surface = StraightRoad(length=float(x0.max() + horizon + 50.0), width=3.5 * lanes)
    return period, surface


def sim_check(n: int, hidden: int, steps: int, warmup: int, device: torch.device,
              seed: int = 0) -> dict:
    """Time ``steps`` simulator steps of ``n`` vehicles driven by a random-init policy."""
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import SceneConfig
    from lasil_pyg.sim.policies import LearnedPolicy
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    t0 = time.perf_counter()
    period, surface = straight_period(n, N_HIST + warmup + steps + 2, seed=seed)
    t_build = time.perf_counter() - t0
    torch.manual_seed(seed)
    scfg = SceneConfig()
    policy = LearnedPolicy(GaussianPolicy(hidden=hidden), scfg, device=device)
    cfg = SimConfig(memory_every=0, goal_threshold=-1.0, seed=seed, device=str(device))
    sim = Simulator(period, surface, policy, cfg, scfg)
    with torch.inference_mode():
        sim.run(N_HIST - 1, warmup)  # allocator, kernels, first-call overheads
        _sync(device)
        _reset_peak(device)
        t0, c0 = time.perf_counter(), time.process_time()
        ro = sim.run(N_HIST - 1, steps)
        _sync(device)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    agent_steps = int(ro.counters["agent_steps"])
    return {"n": n, "hidden": hidden, "steps": steps, "build_s": t_build,
            "ms_per_step": 1e3 * wall / steps, "cpu_ms_per_step": 1e3 * cpu / steps,
            "mean_active": agent_steps / steps, "agent_steps_per_s": agent_steps / wall,
            "stage_ms": {k: 1e3 * v / steps for k, v in ro.timings.items()},
            "nan_guard": int(ro.counters["nan_guard"]), "peak_mb": _peak_mb(device)}


# ----------------------------------------------------------------------- training

def _trainer(device: torch.device, max_steps: int, callbacks: list):
    import lightning.pytorch as pl

    accel = "gpu" if device.type == "cuda" else "cpu"
    return pl.Trainer(max_steps=max_steps, accelerator=accel, devices=1, logger=False,
                      enable_checkpointing=False, limit_val_batches=0, callbacks=callbacks,
                      enable_progress_bar=False, enable_model_summary=False,
                      num_sanity_val_steps=0)


class _StepClock:
    """Lightning callback: wall clock of the steps after ``warmup``, agents, losses."""

    def __new__(cls, *args, **kwargs):  # built on first use so importing needs no Lightning
        from lightning.pytorch.callbacks import Callback

        class StepClock(Callback):
            def __init__(self, warmup: int, device: torch.device):
                self.warmup, self.device = warmup, device
                self.t0 = self.t1 = None
                self.steps = self.agents = 0
                self.losses: list[float] = []

            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
                if trainer.global_step == self.warmup and self.t0 is None:
                    _sync(self.device)
                    _reset_peak(self.device)
                    self.t0 = time.perf_counter()

            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                loss = trainer.callback_metrics.get("train/loss")
                if loss is not None:
                    self.losses.append(float(loss))
                if self.t0 is not None:
                    _sync(self.device)
                    self.steps += 1
                    self.agents += int(batch.num_nodes)
                    self.t1 = time.perf_counter()

        return StepClock(*args, **kwargs)


def train_step_check(tmp: Path, agents: int, hidden: int, steps: int, warmup: int,
                     device: torch.device) -> dict:
    """Paper-size training steps (4 whole scenes of ~``agents`` vehicles), rollouts off."""
    import lightning.pytorch as pl

    from lasil_pyg.callbacks import LearnerRolloutCallback
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.datamodules.pneuma import PneumaDataModule, active_counts, make_toy_cache
    from lasil_pyg.models.lasil_module import LASILModule

    t0 = time.perf_counter()
    # 1 km toy road: the count ramps up for ~250 steps, then holds at ~n_vehicles * 250 / 660
    cache = make_toy_cache(tmp / "paper_cache", n_train=1, n_test=1,
                           n_vehicles=int(agents * 2.5), n_total_steps=700, length=1000.0)
    counts = active_counts(Cache(str(cache)).period("toy0"))
    full = int(0.9 * agents)
    plateau = int(np.argmax(counts >= full))
    t_cache = time.perf_counter() - t0
    pl.seed_everything(0, verbose=False)
    module = LASILModule(variant="lasil", hidden=hidden, buffer_capacity=200)
    dm = PneumaDataModule(str(cache), batch_size=4, val_max_scenes=1, min_agents=full)
    clock = _StepClock(warmup, device)
    # the learner VAE term needs a filled buffer: one rollout at the start, then none
    fill = LearnerRolloutCallback(every_n_steps=10**9, rollout_steps=50, min_start_step=plateau)
    t0 = time.perf_counter()
    _trainer(device, warmup + steps, [clock, fill]).fit(module, dm)
    t_fit = time.perf_counter() - t0
    wall = clock.t1 - clock.t0
    return {"hidden": hidden, "batch": 4, "steps": clock.steps, "cache_s": t_cache,
            "fit_s": t_fit, "s_per_step": wall / clock.steps,
            "samples_per_s": 4 * clock.steps / wall, "agents_per_step": clock.agents / clock.steps,
            "peak_mb": _peak_mb(device)}


def fit_check(tmp: Path, steps: int, hidden: int, n_vehicles: int, device: torch.device) -> dict:
    """A short fit on a small toy cache with learner rollouts every 10 steps."""
    import lightning.pytorch as pl

    from lasil_pyg.callbacks import LearnerRolloutCallback
    from lasil_pyg.datamodules.pneuma import PneumaDataModule, make_toy_cache
    from lasil_pyg.models.lasil_module import LASILModule

    cache = make_toy_cache(tmp / "fit_cache", n_train=2, n_test=1, n_vehicles=n_vehicles,
                           n_total_steps=200)
    pl.seed_everything(0, verbose=False)
    module = LASILModule(variant="lasil", hidden=hidden, buffer_capacity=200)
    dm = PneumaDataModule(str(cache), batch_size=4, crop_radius=60.0, max_agents=48)
    clock = _StepClock(0, device)
    roll = LearnerRolloutCallback(every_n_steps=10, rollout_steps=20, min_start_step=N_HIST)
    _reset_peak(device)
    t0 = time.perf_counter()
    _trainer(device, steps, [clock, roll]).fit(module, dm)
    _sync(device)
    wall = time.perf_counter() - t0
    losses = [v for v in clock.losses if math.isfinite(v)]
    return {"hidden": hidden, "steps": clock.steps, "wall_s": wall,
            "steps_per_s": clock.steps / wall, "rollout_s": roll.rollout_seconds,
            "refills": roll.n_refills, "first_loss": losses[0] if losses else float("nan"),
            "last_loss": losses[-1] if losses else float("nan"),
            "finite": len(losses) == len(clock.losses) and bool(losses),
            "peak_mb": _peak_mb(device)}


# -------------------------------------------------------------------------- main

def _mb(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--quick", action="store_true",
                    help="tiny sizes (CPU smoke test): 100/300 agents, hidden 64, few steps")
    ap.add_argument("--agents", type=int, nargs="+", default=None,
                    help="simulator sizes (default 1000 5000 20000)")
    ap.add_argument("--sim-hidden", type=int, default=128)
    ap.add_argument("--sim-steps", type=int, default=None)
    ap.add_argument("--sim-warmup", type=int, default=3)
    ap.add_argument("--train-agents", type=int, default=None)
    ap.add_argument("--train-hidden", type=int, default=None)
    ap.add_argument("--train-steps", type=int, default=None)
    ap.add_argument("--fit-steps", type=int, default=None)
    ap.add_argument("--skip", nargs="*", default=[], choices=["sim", "train", "fit"])
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    q = args.quick
    agents = args.agents or ([100, 300] if q else [1000, 5000, 20000])
    sim_steps = args.sim_steps or (3 if q else 20)
    train_agents = args.train_agents or (40 if q else 515)
    train_hidden = args.train_hidden or (64 if q else 512)
    train_steps = args.train_steps or (2 if q else 10)
    fit_steps = args.fit_steps or (6 if q else 40)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("gpu_check: --device cuda but CUDA is not available "
                         "(use --device cpu --quick for a smoke test)")
    t_start = time.perf_counter()
    out: dict = {"info": device_info(device), "quick": q, "sim": [], "train": None, "fit": None}
    info = out["info"]
    print("device:", ", ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    if "sim" not in args.skip:
        print(f"\nsimulator: straight road, random-init policy hidden {args.sim_hidden}, "
              f"sampling + route projection + LQR, {sim_steps} timed steps")
        print(f"{'agents':>7} {'ms/step':>9} {'CPU ms':>8} {'agent-steps/s':>14} "
              f"{'peak MB':>8}  stages ms/step")
        for n in agents:
            r = sim_check(n, args.sim_hidden, sim_steps, args.sim_warmup, device)
            out["sim"].append(r)
            stages = " ".join(f"{k} {v:.1f}" for k, v in r["stage_ms"].items())
            print(f"{n:7d} {r['ms_per_step']:9.1f} {r['cpu_ms_per_step']:8.1f} "
                  f"{r['agent_steps_per_s']:14.0f} {_mb(r['peak_mb']):>8}  {stages}", flush=True)
        if len(out["sim"]) >= 2:
            a, b = out["sim"][0], out["sim"][-1]
            scale = (b["ms_per_step"] / a["ms_per_step"]) / (b["n"] / a["n"])
            out["sim_scaling"] = scale
            print(f"cost per agent at {b['n']} vs {a['n']} agents: {scale:.2f}x (1 = linear)")
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as d:
        tmp = Path(d)
        if "train" not in args.skip:
            r = train_step_check(tmp, train_agents, train_hidden, train_steps, 2, device)
            out["train"] = r
            print(f"\ntraining step (lasil, hidden {r['hidden']}, 4 whole scenes of "
                  f"~{r['agents_per_step'] / 4:.0f} agents, rollouts off): "
                  f"{r['s_per_step']:.3f} s/step = {r['samples_per_s']:.1f} samples/s over "
                  f"{r['steps']} steps; peak {_mb(r['peak_mb'])} MB (cache {r['cache_s']:.0f} s, "
                  f"fit {r['fit_s']:.0f} s)", flush=True)
        if "fit" not in args.skip:
            r = fit_check(tmp, fit_steps, 64 if q else 128, 20 if q else 30, device)
            out["fit"] = r
            print(f"\nshort fit (lasil, hidden {r['hidden']}, toy cache, rollouts every 10 "
                  f"steps): {r['steps']} steps in {r['wall_s']:.1f} s = {r['steps_per_s']:.2f} "
                  f"steps/s (rollouts {r['rollout_s']:.1f} s, {r['refills']} refills); loss "
                  f"{r['first_loss']:.3f} -> {r['last_loss']:.3f}, all finite: {r['finite']}; "
                  f"peak {_mb(r['peak_mb'])} MB", flush=True)
    out["total_s"] = time.perf_counter() - t_start
    out["info"]["load_after"] = [round(v, 2) for v in os.getloadavg()]
    print(f"\ntotal {out['total_s']:.0f} s; load average after "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2, default=float))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
