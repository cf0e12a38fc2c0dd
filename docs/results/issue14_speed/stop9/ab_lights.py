"""A/B in one process: the learned long-term rollouts of the demo (one seed, both test periods
as episodes of one state) with the run's light table and without it (budget 0 = the
per-step light_state call), alternated; positions compared bit for bit."""
import time
from dataclasses import replace
import numpy as np, torch
torch.set_num_threads(1)
from lasil_pyg import evaluate as ev
from lasil_pyg.data.cache import Cache
from lasil_pyg.roads.network import RoadNetwork
from lasil_pyg.sim import simulator as S
cache = Cache("/work/bench/demo/cache/town")
net = RoadNetwork.load(cache.network_path)
cfg = replace(ev.EvalConfig(n_scenes=4, n_rollouts=20), long_s=800.0)
learned = ev.learned_method("/work/bench/demo/runs/demo_lasil/checkpoints/last.ckpt", net)
jobs = [(period, start, n, 0) for _, period, start, n in ev._long_periods(cache, cfg)]
learned.episodes(jobs)
res, pos = {0.0: [], 64.0: []}, {}
for rep in range(6):
    for budget in (0.0, 64.0):
        S.LIGHT_TABLE_BUDGET_MB = budget
        t0 = time.thread_time(); ros = learned.episodes(jobs); w = time.thread_time() - t0
        res[budget].append(1e3 * w / (ros[0].n_steps - 1))
        pos.setdefault(budget, [r.pos for r in ros])
print("per-step light_state:", " ".join(f"{x:.2f}" for x in res[0.0]), "ms/step (thread CPU time)")
print("run's light table:   ", " ".join(f"{x:.2f}" for x in res[64.0]), "ms/step (thread CPU time)")
print("median ratio", np.median(res[64.0]) / np.median(res[0.0]))
print("positions bit-identical:", all(np.array_equal(a, b, equal_nan=True) for a, b in zip(pos[0.0], pos[64.0])))
