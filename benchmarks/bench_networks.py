"""Forward + backward time and peak memory of the LASIL networks on big scenes.

A batch of ``--scenes`` synthetic scenes of ``--agents`` agents each (uniform in a square
sized for ~5 neighbours within 20 m, random headings), for the paper's width (512) and the
CPU width (128). Each (network, width) runs in a fresh subprocess so that the peak resident
memory (``ru_maxrss``, minus the same process's level right before the model is built) is
its own; on CUDA the peak allocated memory is reported instead.

    python benchmarks/bench_networks.py                    # 4 x 1000 agents, hidden 512/128
    python benchmarks/bench_networks.py --agents 200 --repeats 2   # quick
    python benchmarks/bench_networks.py --threads 1 --nets policy --hidden 512 \
        --scenes 2 --agents 1030 --convs egat egat-propagate gatv2   # the conv layers

``--convs``: ``egat`` (EGATConv's default node-level path), ``egat-propagate`` (EGATConv with
``fused = False``: PyG's literal ``propagate``/``message``), ``gatv2`` (PyG's GATv2Conv).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time

import numpy as np
import torch
from torch_geometric.data import Batch

from lasil_pyg.features import LIGHT_NONE
from lasil_pyg.models import ContextConditionedVAE, GaussianPolicy, NaiveVAE
from lasil_pyg.models.policy import GaussianPolicy as _GP
from lasil_pyg.scene import SceneConfig, build_scene

NETS = {"policy": GaussianPolicy, "vae": ContextConditionedVAE, "naive_vae": NaiveVAE}
CONVS = ("egat", "egat-propagate", "gatv2")


def synthetic_scene(n: int, seed: int, cfg: SceneConfig):
    rng = np.random.default_rng(seed)
    side = math.sqrt(n * math.pi * cfg.radius ** 2 / 5.0)  # ~5 neighbours within the radius
    cur = rng.uniform(0, side, (n, 2))
    ang = rng.uniform(-math.pi, math.pi, n)
    u = np.stack([np.cos(ang), np.sin(ang)], 1)
    speed = rng.uniform(0, 14, (n, 1))
    t = np.arange(-cfg.n_past + 1, cfg.n_future + 1) * 0.4
    traj = cur[:, None] + t[None, :, None] * (speed * u)[:, None]
    s = np.arange(1, cfg.n_waypoints + 1) * cfg.waypoint_spacing
    light = np.zeros((n, 4), np.float32)
    light[:, 0] = LIGHT_NONE
    return build_scene(traj[:, :cfg.n_past], np.ones((n, cfg.n_past), bool),
                       rng.integers(0, 6, n), cur + 200 * u, cur[:, None] + s[None, :, None] *
                       u[:, None], np.full((n, cfg.n_waypoints), 7.0), light, cfg,
                       future_world=traj[:, cfg.n_past:])


def build_model(net: str, hidden: int, conv: str) -> torch.nn.Module:
    """``NETS[net]`` with the graph convolution ``conv`` (one of ``CONVS``)."""
    from lasil_pyg.models import EGATConv

    model = NETS[net](hidden=hidden, conv="gatv2" if conv == "gatv2" else "egat")
    if conv == "egat-propagate":
        for m in model.modules():
            if isinstance(m, EGATConv):
                m.fused = False
    return model


def worker(net: str, hidden: int, agents: int, scenes: int, repeats: int, device: str,
           conv: str = "egat") -> dict:
    cfg = SceneConfig()
    t0 = time.perf_counter()
    batch = Batch.from_data_list([synthetic_scene(agents, k, cfg) for k in range(scenes)])
    build_s = (time.perf_counter() - t0) / scenes
    batch = batch.to(device)
    base_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    torch.manual_seed(0)
    model = build_model(net, hidden, conv).to(device).train()
    n_params = sum(p.numel() for p in model.parameters())

    def step():
        model.zero_grad(set_to_none=True)
        if net == "policy":
            mean, L = model(batch)
            loss = _GP.nll(mean, L, batch.future, batch.future_mask)
        else:
            parts = model.loss(batch)
            loss = parts["recon_nll"] + parts["kl"]
        loss.backward()
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    step()  # warm-up
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    if device.startswith("cuda"):
        peak_mb = torch.cuda.max_memory_allocated() / 2 ** 20
    else:
        peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_kb) / 1024
    return {"net": net, "conv": conv, "hidden": hidden, "nodes": batch.num_nodes,
            "edges": batch.edge_index.shape[1], "params": n_params,
            "fwd_bwd_ms": 1000 * float(np.median(times)), "peak_mb": peak_mb,
            "scene_build_ms": 1000 * build_s, "threads": torch.get_num_threads()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=1000)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--hidden", type=int, nargs="+", default=[512, 128])
    p.add_argument("--nets", nargs="+", default=["policy", "vae"], choices=sorted(NETS))
    p.add_argument("--convs", nargs="+", default=["egat"], choices=CONVS,
                   help="graph convolutions to time (default: EGATConv's default path)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--worker", nargs=3, metavar=("NET", "HIDDEN", "CONV"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    if a.worker:
        print(json.dumps(worker(a.worker[0], int(a.worker[1]), a.agents, a.scenes, a.repeats,
                                a.device, a.worker[2])))
        return 0
    print(f"device={a.device}  batch = {a.scenes} scenes x {a.agents} agents, "
          f"median of {a.repeats} forward+backward steps")
    print(f"{'net':10s} {'conv':14s} {'hidden':>6s} {'params':>9s} {'edges':>7s} "
          f"{'fwd+bwd ms':>11s} {'peak MB':>8s}")
    rows = []
    for net in a.nets:
        for conv in a.convs:
            for h in a.hidden:
                out = subprocess.run([sys.executable, __file__, "--worker", net, str(h), conv,
                                      "--agents", str(a.agents), "--scenes", str(a.scenes),
                                      "--repeats", str(a.repeats), "--device", a.device,
                                      "--threads", str(a.threads)],
                                     capture_output=True, text=True, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(r)
                print(f"{net:10s} {conv:14s} {h:6d} {r['params']:9d} {r['edges']:7d} "
                      f"{r['fwd_bwd_ms']:11.1f} {r['peak_mb']:8.1f}")
    for net in a.nets:
        for conv in a.convs:
            by = {r["hidden"]: r for r in rows if r["net"] == net and r["conv"] == conv}
            if len(a.hidden) >= 2:
                h0, h1 = a.hidden[0], a.hidden[1]
                ratio_t = by[h0]["fwd_bwd_ms"] / by[h1]["fwd_bwd_ms"]
                ratio_m = by[h0]["peak_mb"] / max(by[h1]["peak_mb"], 1e-9)
                print(f"{net} ({conv}): hidden {h0} / {h1}: time x{ratio_t:.1f}, "
                      f"memory x{ratio_m:.1f}")
    print(f"scene build: {rows[0]['scene_build_ms']:.1f} ms per {a.agents}-agent scene; "
          f"torch threads {rows[0]['threads']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
