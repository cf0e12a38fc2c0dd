"""The results benchmark: BC vs LASIL vs SUMO on the synthetic town, 3 training seeds.

For each seed: train BC and LASIL (CPU-sized demo configs, ``seed_everything`` = seed),
evaluate both with the paper's protocols (evaluation seed = training seed), and the SUMO
baseline (IDM calibrated once on the training periods, simulated with SUMO seed = seed).
Prints the results table (mean ± std over the seeds; the data is SYNTHETIC) and one verdict
line per claim of the issue:

- LASIL better than BC on long-term density RMSE, speed RMSE and off-road rate;
- LASIL better than SUMO on short-term position RMSE.

Usage (hours on 2 CPU cores at the paper's protocol sizes; use the size options)::

    python benchmarks/bench_results.py --out bench_out [--seeds 3] [--max-steps N]
        [--scenes 32 --rollouts 20] [--long-seconds 800] [--cache EXISTING_CACHE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

CLAIMS = [
    ("LASIL", "BC", "long", "density_rmse", "long-term density RMSE"),
    ("LASIL", "BC", "long", "speed_rmse", "long-term speed RMSE"),
    ("LASIL", "BC", "long", "offroad", "long-term off-road rate"),
    ("LASIL", "SUMO", "short", "pos_rmse", "short-term position RMSE"),
]


def verdicts(results: dict) -> list[str]:
    """One line per claim: means, per-seed wins, and whether the gap exceeds the spread."""
    lines = []
    for a, b, proto, key, label in CLAIMS:
        va = np.asarray(results.get(a, {}).get(proto, {}).get(key, []), dtype=np.float64)
        vb = np.asarray(results.get(b, {}).get(proto, {}).get(key, []), dtype=np.float64)
        if va.size == 0 or vb.size == 0:
            lines.append(f"[n/a ] {a} vs {b} on {label}: missing results")
            continue
        n = min(len(va), len(vb))
        wins = int((va[:n] < vb[:n]).sum())
        ma, mb = float(np.nanmean(va)), float(np.nanmean(vb))
        spread = float(np.nanstd(va) + np.nanstd(vb))
        ok = ma < mb
        clear = abs(ma - mb) > spread
        tag = "PASS" if ok else "FAIL"
        lines.append(f"[{tag}] {a} {'<' if ok else '>='} {b} on {label}: {ma:.4g} vs {mb:.4g} "
                     f"(lower is better; {a} wins {wins}/{n} seeds; gap "
                     f"{'exceeds' if clear else 'within'} the summed std {spread:.3g})")
    return lines


def main(argv: list[str] | None = None) -> int:
    import torch

    from lasil_pyg import synth
    from lasil_pyg.baselines.cli import calibrate_cache
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.data.prepare import prepare
    from lasil_pyg.demo import SYNTHETIC_NOTE, _find_net, _raw_dir, train
    from lasil_pyg.evaluate import (
        EvalConfig,
        evaluate_methods,
        learned_method,
        sumo_method,
        write_results,
    )
    from lasil_pyg.roads.network import RoadNetwork

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--preset", default="town")
    ap.add_argument("--cache", default=None, help="use an existing prepared cache")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="training steps (default: the demo configs' own)")
    ap.add_argument("--scenes", type=int, default=32)
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--long-seconds", type=float, default=800.0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    out = Path(args.out)
    print(SYNTHETIC_NOTE, flush=True)
    if args.cache:
        cache_dir = Path(args.cache)
    else:
        root = Path(synth.generate(preset=args.preset, out=out / "data", seed=0))
        cache_dir = out / "cache"
        if not (cache_dir / "manifest.json").is_file():
            prepare(_raw_dir(root), _find_net(root), cache_dir, workers=1, lights_from_net=True)
    cache = Cache(cache_dir)
    net = RoadNetwork.load(cache.network_path)
    cfg = EvalConfig(n_scenes=args.scenes, n_rollouts=args.rollouts, long_s=args.long_seconds)
    cal = calibrate_cache(cache, out / "results")
    results: dict = {}
    for seed in range(args.seeds):
        methods = {}
        for name, config in (("BC", "demo_bc.yaml"), ("LASIL", "demo_lasil.yaml")):
            print(f"[bench {time.perf_counter() - t0:.0f}s] seed {seed}: training {name}",
                  flush=True)
            ck = train(config, cache_dir, out / "runs", f"{name.lower()}_seed{seed}",
                       args.max_steps, ["--seed_everything", str(seed)])
            methods[name] = learned_method(ck, net)
        methods["SUMO"] = sumo_method(net, cache.network_path, cal)
        r, _ = evaluate_methods(cache, methods, net, "all", [seed], cfg)
        for name, d in r.items():
            dst = results.setdefault(name, {"short": {}, "long": {}})
            for proto, metrics in d.items():
                for k, v in metrics.items():
                    dst[proto].setdefault(k, []).extend(v)
        # partial results after every seed, so a killed run still leaves tables
        write_results(results, out / "results", f"Benchmark ({seed + 1} seed(s), "
                      f"{args.preset})", synthetic=True, cfg=cfg)
    table = write_results(results, out / "results", f"Benchmark: {args.seeds} seeds, "
                          f"{args.preset} (SYNTHETIC)", synthetic=True, cfg=cfg)
    lines = verdicts(results)
    (out / "results" / "verdicts.txt").write_text("\n".join(lines) + "\n")
    (out / "results" / "bench_meta.json").write_text(json.dumps(
        {"seeds": args.seeds, "preset": args.preset, "max_steps": args.max_steps,
         "scenes": args.scenes, "rollouts": args.rollouts, "long_seconds": args.long_seconds,
         "wall_s": time.perf_counter() - t0}, indent=1))
    print(table)
    print("\n".join(lines))
    print(f"wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
