"""Evaluation speed: the short-term protocol of a learned method next to the SUMO baseline's,
measured in one run on the same scenes.

The learned method runs three ways: as replicas of one simulator state (the default in
``evaluate``: one scene graph, policy forward, projection and LQR per step for all rollouts of
a scene, :meth:`~lasil_pyg.sim.simulator.Simulator.run_replicas`), as separate simulators
with one joint policy forward per step (:func:`lasil_pyg.sim.batched.run_batched`), and one
rollout at a time.

Usage::

    python benchmarks/bench_eval.py --cache data/bench_cache \\
        --ckpt runs/demo_lasil/checkpoints/last.ckpt --scenes 8 --rollouts 20

Prints the wall time and process CPU time of each, the ratios to SUMO and the load average;
one torch thread (as ``lasil-pyg evaluate``). SUMO is calibrated on the cache's training
periods first (not timed). ``--skip-one-at-a-time`` drops the slowest variant.
``--long-seconds S`` also times the long-term protocol (one S-second rollout per test
period, metrics included) of SUMO and the learned method (800 = the paper's protocol), for
one evaluation seed and, with ``--long-seeds K``, for K seeds, as ``lasil-pyg evaluate
--seeds K`` runs them (the learned method's rollouts of all test periods and seeds as
episodes of one simulator; SUMO one rollout at a time), and the learned method one rollout
at a time too (``--no-batched``). The long-term lines also print the mean number of
vehicles at once of each method and of the recording in the same windows: a method that keeps
its vehicles in the network longer simulates (and scores) more agent-steps.

``--repeats R`` runs every protocol's methods R times, in turn (SUMO, learned, ..., SUMO,
learned, ...), and prints each round's ratios and then their median and range: on a shared
machine one round's ratio moves by 10-20% with the load.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--ckpt", required=True, help="a LASIL/BC/RL checkpoint")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_eval_out", help="calibration output folder")
    ap.add_argument("--skip-one-at-a-time", action="store_true")
    ap.add_argument("--long-seconds", type=float, default=0.0,
                    help="also time the long-term protocol with rollouts this long (0: no)")
    ap.add_argument("--long-seeds", type=int, default=1,
                    help="evaluation seeds of the long-term timing (seeds 0 .. K-1)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="rounds of every protocol's methods, in turn (median and range)")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {a.repeats}")
    import os

    import torch

    torch.set_num_threads(1)
    from lasil_pyg import evaluate as ev
    from lasil_pyg.baselines.calibration import calibrate_cache
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.roads.network import RoadNetwork

    cache = Cache(a.cache)
    net = RoadNetwork.load(cache.network_path)
    cfg = ev.EvalConfig(n_scenes=a.scenes, n_rollouts=a.rollouts)
    learned = ev.learned_method(a.ckpt, net)
    separate = _separate_simulators(learned)
    cal = calibrate_cache(cache, Path(a.out))
    sumo = ev.sumo_method(net, cache.network_path, cal)
    runs = [("SUMO", sumo, cfg), ("learned, replicas", learned, cfg),
            ("learned, separate sims", separate, cfg)]
    if not a.skip_one_at_a_time:
        runs.append(("learned, one at a time", learned, replace(cfg, batched=False)))
    print(f"load average before: {os.getloadavg()[0]:.2f}", flush=True)
    rounds = []
    for r in range(a.repeats):
        times = {}
        for name, fn, c in runs:
            t0, c0 = time.perf_counter(), time.process_time()
            ev.evaluate_short(cache, fn, c, a.seed, net, log=None)
            times[name] = (time.perf_counter() - t0, time.process_time() - c0)
            print(f"{name:>24}: {times[name][0]:7.1f} s wall, {times[name][1]:7.1f} s CPU "
                  f"({a.scenes} scenes x {a.rollouts} rollouts of {cfg.short_s:g} s; load "
                  f"{os.getloadavg()[0]:.2f}){_round(r, a.repeats)}", flush=True)
        _ratios(times, "SUMO")
        rounds.append(times)
    _summary(rounds, "SUMO", "short term")
    if a.long_seconds > 0:
        lcfg = replace(cfg, long_s=float(a.long_seconds))
        for k in sorted({1, a.long_seeds}):
            seeds = list(range(a.seed, a.seed + k))
            long_runs = [("SUMO, long term", sumo, lcfg), ("learned, long term", learned, lcfg),
                         ("learned, long, one at a time", learned, replace(lcfg, batched=False))]
            rounds = []
            for r in range(a.repeats):
                long_times = {}
                for name, fn, c in long_runs:
                    t0, c0 = time.perf_counter(), time.process_time()
                    _, details = ev.evaluate_methods(cache, {name: fn}, net, "long", seeds, c,
                                                     log=None)
                    long_times[name] = (time.perf_counter() - t0, time.process_time() - c0)
                    at_once = np.mean([agents for x in details[name] for agents, _ in x.runtime])
                    print(f"{name:>24}: {long_times[name][0]:7.1f} s wall, "
                          f"{long_times[name][1]:7.1f} s CPU ({k} seed(s) x one "
                          f"{a.long_seconds:g} s rollout per test period, {at_once:.0f} "
                          f"vehicles at once; load {os.getloadavg()[0]:.2f})"
                          f"{_round(r, a.repeats)}", flush=True)
                if r == 0:
                    print(f"recorded: {_recorded_at_once(cache, lcfg):.0f} vehicles at once in "
                          f"the same windows (the work differs where a method keeps vehicles "
                          f"longer)")
                _ratios(long_times, "SUMO, long term")
                rounds.append(long_times)
            _summary(rounds, "SUMO, long term", f"long term, {k} seed(s)")
    return 0


def _round(r: int, repeats: int) -> str:
    return f" [round {r + 1}/{repeats}]" if repeats > 1 else ""


def _ratios(times: dict, base: str) -> None:
    w, c = times[base]
    for name, (tw, tc) in times.items():
        if name != base:
            print(f"{name} / {base}: {tw / w:.2f}x the wall time, {tc / c:.2f}x the CPU time")


def _summary(rounds: list[dict], base: str, label: str) -> None:
    """Median and range over the rounds of each method's wall-time ratio to ``base``."""
    if len(rounds) < 2:
        return
    for name in rounds[0]:
        if name == base:
            continue
        q = [t[name][0] / t[base][0] for t in rounds]
        print(f"{label}, {name} / {base} over {len(q)} rounds: median {np.median(q):.2f}x "
              f"(range {min(q):.2f}-{max(q):.2f}x) the wall time")


def _recorded_at_once(cache, cfg) -> float:
    """Mean number of recorded vehicles per step over the long-term windows (each window
    weighted as one rollout, as the methods' runtime samples are)."""
    from lasil_pyg import evaluate as ev

    means = []
    for _, period, start, n in ev._long_periods(cache, cfg):
        first, last = np.asarray(period.first_step), np.asarray(period.last_step)
        lo, hi = np.maximum(first, start), np.minimum(last, start + n)
        means.append(np.clip(hi - lo + 1, 0, None).sum() / (n + 1))
    return float(np.mean(means))


def _separate_simulators(learned):
    """The learned method with ``many`` = one simulator per seed stepped by ``run_batched``
    (one joint policy forward per step; scene, projection and LQR per simulator)."""
    from lasil_pyg.sim.batched import run_batched
    from lasil_pyg.sim.simulator import Simulator

    policy, net, sim_cfg = learned.parts

    def many(period, start_step, n_steps, seeds):
        sims = [Simulator(period, net, policy, replace(sim_cfg, seed=int(s)), policy.scene_cfg)
                for s in seeds]
        return run_batched(sims, policy, start_step, n_steps)

    def rollout(period, start_step, n_steps, seed):
        return learned(period, start_step, n_steps, seed)

    rollout.many = many
    return rollout


if __name__ == "__main__":
    raise SystemExit(main())
