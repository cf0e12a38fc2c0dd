"""Evaluation speed: the short-term protocol of a learned method (batched and one rollout at a
time) next to the SUMO baseline's, measured in one run on the same scenes.

Usage::

    python benchmarks/bench_eval.py --cache data/bench_cache \\
        --ckpt runs/demo_lasil/checkpoints/last.ckpt --scenes 8 --rollouts 20

Prints the wall time of each and the ratios; one torch thread (as ``lasil-pyg evaluate``).
SUMO is calibrated on the cache's training periods first (not timed).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--ckpt", required=True, help="a LASIL/BC/RL checkpoint")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_eval_out", help="calibration output folder")
    a = ap.parse_args(argv)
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
    cal = calibrate_cache(cache, Path(a.out))
    sumo = ev.sumo_method(net, cache.network_path, cal)
    times = {}
    for name, fn, c in (("SUMO", sumo, cfg), ("learned, batched", learned, cfg),
                        ("learned, one at a time", learned, replace(cfg, batched=False))):
        t0 = time.perf_counter()
        ev.evaluate_short(cache, fn, c, a.seed, net, log=None)
        times[name] = time.perf_counter() - t0
        print(f"{name:>24}: {times[name]:7.1f} s  ({a.scenes} scenes x {a.rollouts} rollouts "
              f"of {cfg.short_s:g} s)", flush=True)
    s = times["SUMO"]
    print(f"learned batched / SUMO: {times['learned, batched'] / s:.2f}x the time; "
          f"one at a time / SUMO: {times['learned, one at a time'] / s:.2f}x; batching "
          f"speed-up {times['learned, one at a time'] / times['learned, batched']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
