"""Tenth stop A/B: the simulator step at 1,000 Athens vehicles with each of this stop's compiled
pieces on, alternated in one process with all of them off (their torch ops, the KD-tree).

Runs against the code of its stop, whose modules each held a handle on the compiled module;
the eleventh stop replaced them by one accessor (``lasil_pyg.scene.kernel``): re-run it at
``git checkout 9c74ee6``.

Pieces (each a module's handle on ``lasil_pyg.scene._frame_kernel``, set to None for "off"):
``grid`` (neighbour search + edge features, scene/graph.py), ``plan`` (GaussianPolicy.
world_plan), ``inputs`` (scene/transforms.node_inputs), ``attention`` (EGATConv's inference
edge work), ``lqr`` (PlanPostprocessor.smooth's input). Every configuration must give the same
rollout positions (checked). A random-init hidden-128 policy, its own plans, one torch thread.

Usage: ``python ab_stop10.py ROUNDS`` (from the repository root, ../shared/data beside it).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_sim as bs  # noqa: E402

from lasil_pyg.models import egat_conv, policy  # noqa: E402
from lasil_pyg.models.policy import GaussianPolicy  # noqa: E402
from lasil_pyg.roads.network import RoadNetwork  # noqa: E402
from lasil_pyg.scene import SceneConfig, graph, transforms  # noqa: E402
from lasil_pyg.sim import postprocess  # noqa: E402
from lasil_pyg.sim.policies import LearnedPolicy  # noqa: E402
from lasil_pyg.sim.simulator import SimConfig, Simulator  # noqa: E402

KERNEL = graph._KERNEL
PIECES = {"grid": (graph, "_KERNEL"), "plan": (policy, "_KERNEL"),
          "inputs": (transforms, "_KERNEL"), "attention": (egat_conv, "_KERNEL"),
          "lqr": (postprocess, "_SCENE_KERNEL")}
STEPS = 20


def run(period, surface, on: set[str]) -> tuple[float, dict, np.ndarray]:
    for name, (module, attr) in PIECES.items():
        setattr(module, attr, KERNEL if name in on else None)
    torch.manual_seed(0)
    scfg = SceneConfig()
    sim = Simulator(period, surface, LearnedPolicy(GaussianPolicy(hidden=128), scfg),
                    SimConfig(memory_every=0, goal_threshold=-1.0, seed=0), scfg)
    sim.run(bs.N_HIST - 1, 2)
    t0 = time.perf_counter()
    ro = sim.run(bs.N_HIST - 1, STEPS)
    ms = (time.perf_counter() - t0) / STEPS * 1e3
    return ms, {k: 1e3 * v / STEPS for k, v in ro.timings.items()}, ro.pos


def main() -> int:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    torch.set_num_threads(1)
    net = RoadNetwork.load(bs.ATHENS / "all.net.xml.gz")
    net.project_to_road(np.zeros((1, 2)))
    period, surface = bs.athens_scenario(net, 1000, bs.N_HIST + STEPS + 12)
    configs = {"off": set(), **{k: {k} for k in PIECES}, "all": set(PIECES)}
    res: dict[str, list] = {k: [] for k in configs}
    ref = None
    for r in range(rounds):
        for name, on in configs.items():
            ms, stages, pos = run(period, surface, on)
            res[name].append((ms, stages))
            if ref is None:
                ref = pos
            assert np.array_equal(pos, ref, equal_nan=True), f"{name}: positions differ"
            print(f"round {r + 1} {name:9s} {ms:6.2f} ms/step | " + " ".join(
                f"{k}={v:.2f}" for k, v in stages.items()), flush=True)
    med = {k: float(np.median([m for m, _ in v])) for k, v in res.items()}
    for name in configs:
        st = {k: float(np.median([s[k] for _, s in res[name]])) for k in res[name][0][1]}
        print(f"median {name:9s} {med[name]:6.2f} ms/step ({med['off'] / med[name]:.2f}x "
              "of off) | " + " ".join(f"{k}={v:.2f}" for k, v in st.items()))
    print("rollout positions equal in every configuration: True")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
