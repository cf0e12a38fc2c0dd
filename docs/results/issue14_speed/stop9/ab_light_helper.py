"""Time spent in Simulator._light_of per step (wrapper), with and without the run's light
table, alternated in one process on the demo's learned long-term rollouts (200 steps)."""
import time, functools
from dataclasses import replace
import numpy as np, torch
torch.set_num_threads(1)
from lasil_pyg import evaluate as ev
from lasil_pyg.data.cache import Cache
from lasil_pyg.roads.network import RoadNetwork
from lasil_pyg.sim import simulator as S
acc = [0.0]
f = S.Simulator._light_of
def w(*a, **k):
    t0 = time.perf_counter()
    try: return f(*a, **k)
    finally: acc[0] += time.perf_counter() - t0
S.Simulator._light_of = w
tb = S.Simulator._light_table
build = [0.0]
def wb(*a, **k):
    t0 = time.perf_counter()
    try: return tb(*a, **k)
    finally: build[0] += time.perf_counter() - t0
S.Simulator._light_table = wb
cache = Cache("/work/bench/demo/cache/town")
net = RoadNetwork.load(cache.network_path)
cfg = replace(ev.EvalConfig(n_scenes=4, n_rollouts=20), long_s=800.0)
learned = ev.learned_method("/work/bench/demo/runs/demo_lasil/checkpoints/last.ckpt", net)
jobs = [(period, start, n, 0) for _, period, start, n in ev._long_periods(cache, cfg)]
res = {0.0: [], 64.0: []}; builds = []
for rep in range(3):
    for budget in (0.0, 64.0):
        S.LIGHT_TABLE_BUDGET_MB = budget
        acc[0] = 0.0; build[0] = 0.0
        ros = learned.episodes(jobs)
        res[budget].append(1e6 * acc[0] / (ros[0].n_steps - 1))
        if budget: builds.append(1e3 * build[0])
print("per-step light_state:", " ".join(f"{x:.0f}" for x in res[0.0]), "us per step in _light_of")
print("run's light table:   ", " ".join(f"{x:.0f}" for x in res[64.0]), "us per step in _light_of;",
      "table built in", " ".join(f"{x:.1f}" for x in builds), "ms per run")
