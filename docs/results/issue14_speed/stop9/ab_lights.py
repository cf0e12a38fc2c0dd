"""A/B of the run's light table (ninth stop), alternated in one process.

The learned long-term rollouts of the demo (one seed, the test periods as episodes of one
simulator state) with ``LIGHT_TABLE_BUDGET_MB = 0`` (the per-step ``light_state`` call) and
with the default budget (the table): wall time spent in ``Simulator._light_of`` per step
(a timing wrapper), the table's build time, the whole rollouts' thread CPU time per step,
and whether the positions are bit-identical.

Usage: ``python ab_lights.py CACHE CKPT [--reps 3]`` (``CACHE`` = the demo's
``cache/town``, ``CKPT`` = ``runs/demo_lasil/checkpoints/last.ckpt``).
"""

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from lasil_pyg import evaluate as ev
from lasil_pyg.data.cache import Cache
from lasil_pyg.roads.network import RoadNetwork
from lasil_pyg.sim import simulator as sim_mod


def timed(owner, name: str, acc: list) -> None:
    """Wrap ``owner.name`` so that its wall time adds up in ``acc[0]``."""
    fn = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.perf_counter() - t0

    setattr(owner, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("ckpt")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(1)
    lookup, build = [0.0], [0.0]
    timed(sim_mod.Simulator, "_light_of", lookup)
    timed(sim_mod.Simulator, "_light_table", build)
    cache = Cache(a.cache)
    net = RoadNetwork.load(cache.network_path)
    cfg = replace(ev.EvalConfig(), long_s=800.0)
    learned = ev.learned_method(a.ckpt, net)
    jobs = [(period, start, n, 0) for _, period, start, n in ev._long_periods(cache, cfg)]
    budgets = {"per-step light_state": 0.0, "run's light table": sim_mod.LIGHT_TABLE_BUDGET_MB}
    res = {k: {"light_us": [], "build_ms": [], "cpu_ms": []} for k in budgets}
    pos = {}
    learned.episodes(jobs)  # warm-up
    for _ in range(a.reps):
        for name, budget in budgets.items():
            sim_mod.LIGHT_TABLE_BUDGET_MB = budget
            lookup[0] = build[0] = 0.0
            c0 = time.thread_time()
            ros = learned.episodes(jobs)
            steps = ros[0].n_steps - 1
            res[name]["cpu_ms"].append(1e3 * (time.thread_time() - c0) / steps)
            res[name]["light_us"].append(1e6 * lookup[0] / steps)
            res[name]["build_ms"].append(1e3 * build[0])
            pos.setdefault(name, [r.pos for r in ros])
    for name, r in res.items():
        print(f"{name:>21}: _light_of " + " ".join(f"{x:.0f}" for x in r["light_us"])
              + " us/step; table built in " + " ".join(f"{x:.1f}" for x in r["build_ms"])
              + " ms/run; rollouts " + " ".join(f"{x:.2f}" for x in r["cpu_ms"])
              + " ms/step (thread CPU)")
    same = all(np.array_equal(x, y, equal_nan=True) for x, y in zip(*pos.values()))
    print("positions bit-identical:", same)


if __name__ == "__main__":
    main()
