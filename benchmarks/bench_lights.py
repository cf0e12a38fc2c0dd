"""Light-schedule estimation on held-out synthetic data: tune on some periods, report on others.

    python benchmarks/bench_lights.py --tune SYNTH:CACHE [SYNTH:CACHE ...] \\
        --held-out SYNTH:CACHE [...] [--search]

Each ``SYNTH:CACHE`` pair is a ``lasil-pyg synth`` output (its manifest gives every file's
``sumo_time_at_file_start``, which shifts the net's true ``tlLogic`` programs into period
time) and the cache ``lasil-pyg prepare`` (or ``benchmarks/bench_prepare.py``) made of it.
For every period the schedule is estimated from the prepared tracks alone
(:func:`lasil_pyg.roads.lights.estimate_schedule`) and scored against the truth on every
signalised edge (:func:`~lasil_pyg.roads.lights.schedule_accuracy`: share of 0.4 s steps
whose state none/red/green agrees). The report splits the edges by how their window was
obtained (``onsets``, ``passes``, ``sibling``, ``sparse``, ``neighbour``, ``unknown``) and
repeats the score without the ``neighbour`` guess. ``--search`` runs a coordinate search of
the estimator's parameters on the ``--tune`` sets only and then scores the held-out sets
with the defaults and with the best parameters found.

How the Athens sets of README were made (one SUMO run of 2 x 5 min per set)::

    lasil-pyg synth --net ../shared/data/athens/17.net.xml.gz \\
        --routes ../shared/data/athens/routes17.rou.xml.gz --seed 3 --days 1 \\
        --periods-per-day 2 --period-minutes 5 --test-days 0 --warmup 60 \\
        --step-length 0.4 --frame-dt 0.4 --out /tmp/L/p17
    python benchmarks/bench_prepare.py /tmp/L/p17 --workers 1 --out /tmp/L/c17
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lasil_pyg.roads import lights as L

SEARCH_GRID: dict[str, list] = {
    "min_passes": [10, 15, 20, 30], "pass_weight": [3.0, 6.0, 10.0], "tol": [1.0, 1.5, 2.0],
    "miss_weight": [0.15, 0.25, 0.5], "pass_lag": [0.0, 1.0, 2.0], "clearance": [4.0, 5.0],
    "gap": [4.0, 5.0, 6.0], "sparse_passes": [1, 3],
    "event_kw": [{"near_stop_line": 25.0}, {"near_stop_line": 60.0}, {"min_stop": 5.0}],
}


def load_set(pair: str) -> tuple[str, object, list]:
    """``SYNTH:CACHE`` -> (name, network, [(period id, event args, duration s, truth)])."""
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.roads.network import RoadNetwork

    synth, cache = (Path(p) for p in pair.split(":", 1))
    c = Cache(cache)
    net = RoadNetwork.load(c.network_path, use_cache=False)
    man = json.loads((synth / "manifest.json").read_text())
    shift = {p["file"][:-4]: p["sumo_time_at_file_start"] for p in man["periods"]}
    periods = []
    for pid in c.period_ids():
        p = c.period(pid)
        steps = np.concatenate([np.arange(f, f + k) for f, k in
                                zip(p.first_step, p.n_steps)]) if p.n_vehicles else \
            np.zeros(0, np.int64)
        offsets = np.concatenate([p.offset, [len(p.pos)]]).astype(np.int64)
        truth = L.schedule_from_network(net, time_shift=shift[pid])
        periods.append((pid, (steps * p.dt, p.pos, p.speed, p.edge, offsets),
                        p.n_total_steps * p.dt, truth))
    return synth.name, net, periods


def score(sets: list, detail: bool = False, **kw) -> float:
    """Mean state accuracy over all periods of ``sets``; ``detail`` prints the breakdown."""
    accs = []
    for name, net, periods in sets:
        for pid, args, horizon, truth in periods:
            prov: dict[int, str] = {}
            est = L.estimate_schedule(net, *args, provenance=prov, **kw)
            acc = L.schedule_accuracy(est, truth, None, 0.0, horizon)
            accs.append(acc)
            if not detail:
                continue
            lit = np.flatnonzero(truth.has_light)
            by: dict[str, list[float]] = {}
            for e in lit:
                by.setdefault(prov.get(int(e), "?"), []).append(
                    L.schedule_accuracy(est, truth, [int(e)], 0.0, horizon))
            # the neighbour guesses counted as unknown (wrong at every step)
            no_guess = (sum(sum(v) for k, v in by.items() if k != "neighbour") / len(lit))
            wrong_cycle = int(((est.cycle[lit] > 0) &
                               (np.abs(est.cycle[lit] - truth.cycle[lit]) > 1)).sum())
            parts = ", ".join(f"{k} {len(v)} @ {np.mean(v):.3f}" for k, v in sorted(by.items()))
            print(f"  {name} {pid}: {acc:.3f} ({no_guess:.3f} without the neighbour guess); "
                  f"{len(lit)} signalised edges: {parts}; wrong cycle {wrong_cycle}")
    return float(np.mean(accs)) if accs else float("nan")


def search(sets: list, grid: dict, rounds: int = 1) -> tuple[dict, float]:
    """Coordinate search from the defaults: keep a value when it raises the mean score."""
    best: dict = {}
    cur = score(sets)
    print(f"search: defaults {cur:.4f}", flush=True)
    for _ in range(rounds):
        for key, values in grid.items():
            for v in values:
                cfg = {**best, key: v}
                a = score(sets, **cfg)
                if a > cur + 2e-4:
                    cur, best = a, cfg
                    print(f"  {json.dumps(best)}: {cur:.4f}", flush=True)
    return best, cur


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tune", nargs="*", default=[], help="SYNTH:CACHE pairs to tune on")
    ap.add_argument("--held-out", nargs="+", required=True, help="SYNTH:CACHE pairs to report")
    ap.add_argument("--search", action="store_true", help="coordinate search on --tune")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    tune = [load_set(p) for p in args.tune]
    held = [load_set(p) for p in args.held_out]
    if tune:
        print("tuning sets (defaults):")
        print(f"  mean {score(tune, detail=True):.4f}")
    print("held-out sets (defaults):")
    print(f"  mean {score(held, detail=True):.4f}")
    print(f"  mean without the neighbour guess {score(held, neighbour_fill=False):.4f}")
    if args.search and tune:
        best, val = search(tune, SEARCH_GRID)
        print(f"best on the tuning sets: {json.dumps(best)} ({val:.4f}); held-out with it: "
              f"{score(held, **best):.4f}")
    print(f"{time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
