"""Synthetic generator: time and size of the ``town`` preset, and a check on real Athens demand.

    python benchmarks/bench_synth.py                       # both
    python benchmarks/bench_synth.py --skip-town --athens-minutes 5
    python benchmarks/bench_synth.py --skip-town --athens-routes 17 --seed 3
    python benchmarks/bench_synth.py --skip-town --skip-athens --downtown   # the preset

The Athens part runs one shortened period of the real demand
(``../shared/data/athens/all.net.xml.gz`` + ``routes15.rou.xml.gz``) with the generator's
driver population and prints SUMO's counts: insertions, never inserted (pending), arrivals,
teleports, collisions. Goal: teleports and collisions < 1 %, never inserted < 2 % of vehicles.
Each run also prints its driver population (car-following models per class) and its
kinematics from positions (``lasil_pyg.stats``: stopped share, speed p50/p90, accel. std).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from lasil_pyg.synth import generate

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "athens"


def _report(out: Path, seconds: float, label: str) -> None:
    man = json.loads((out / "manifest.json").read_text())
    tot = {"inserted": 0, "arrived": 0, "teleports": 0, "collisions": 0}
    pend = 0
    first_present = 0
    for i, p in enumerate(man["periods"]):
        for key in tot:
            tot[key] += p["sumo"][key]
        pend = max(pend, p["sumo"]["pending_at_end"])
        if i == 0:
            first_present = p["sumo"]["inserted_so_far"] - p["sumo"]["inserted"]
    veh = first_present + tot["inserted"]
    mean = [p["sumo"]["mean_vehicles"] for p in man["periods"]]
    print(f"{label}: {len(man['periods'])} files, {man['total_bytes'] / 1e6:.1f} MB, "
          f"{seconds:.1f} s wall; vehicles seen {veh} (mean at once "
          f"{sum(mean) / len(mean):.0f}); {tot}; max pending at a period end {pend}")
    if veh:
        # never inserted: of the vehicles due by the end (inserted or still waiting)
        print(f"  teleports {100 * tot['teleports'] / veh:.2f} %, collisions "
              f"{100 * tot['collisions'] / veh:.2f} % of {veh} vehicles; never inserted "
              f"{pend} = {100 * pend / (veh + pend):.2f} % of {veh + pend} due")
    moved = [p["sumo"].get("moved_back", 0) for p in man["periods"]]
    if man.get("routes"):  # given demand: how far upstream / how late vehicles really entered
        import numpy as np

        seen: dict[str, tuple[float, float]] = {}
        for p in man["periods"]:
            gt = json.loads((out / "ground_truth" / (p["file"][:-4] + ".routes.json"))
                            .read_text())
            for g in gt["tracks"].values():
                if "depart_delay_s" in g:
                    seen[g["sumo_id"]] = (g["depart_delay_s"], g["moved_back_m"],
                                          g.get("upstream_edges", 0))
        if seen:
            d, m, u = np.array(list(seen.values())).T
            mm = m[m > 0] if (m > 0).any() else np.zeros(1)
            print(f"  re-inserted upstream of the recorded entry: {sum(moved)} vehicles; of "
                  f"{len(seen)} tracked: moved {int((m > 0).sum())} (median "
                  f"{np.median(mm):.1f} m, max {mm.max():.1f} m), {int((u > 0).sum())} of "
                  f"them on edges prepended to their route (up to {int(u.max())}); depart "
                  f"delay p50 {np.median(d):.1f} / p90 {np.quantile(d, 0.9):.1f} / max "
                  f"{d.max():.1f} s")
    counts = man["population"].get("model_counts")
    if counts:
        print("  population: " + "; ".join(
            f"{c} " + ", ".join(f"{m} {n}" for m, n in sorted(per.items()))
            for c, per in counts.items()))
    from lasil_pyg import stats

    k = stats.summarize(stats.load_kinematics(out / "raw"))
    print(f"  kinematics (positions at 0.4 s): stopped share {k['stopped_share']:.3f}, speed "
          f"p50 {k['speed_p50']:.2f} / p90 {k['speed_p90']:.2f} m/s, accel. std "
          f"{k['accel_std']:.2f} m/s2, |jerk| p90 {k['jerk_abs_p90']:.2f} m/s3")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-town", action="store_true")
    ap.add_argument("--skip-athens", action="store_true")
    ap.add_argument("--athens-minutes", type=int, default=5)
    ap.add_argument("--athens-routes", type=int, default=15, choices=range(15, 20),
                    help="which recorded period's demand (routes15 ... routes19)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the Athens run")
    ap.add_argument("--downtown", action="store_true",
                    help="also run the downtown preset (period N's net with its lights and "
                         "demand, N = --athens-routes) and compare it with the real sample")
    ap.add_argument("--out", type=Path, default=None, help="keep outputs here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        root = args.out or Path(d)
        if not args.skip_town:
            t = time.perf_counter()
            out = generate("town", root / "town", seed=0)
            _report(out, time.perf_counter() - t, "town preset")
        if not args.skip_athens:
            if not (SHARED / "all.net.xml.gz").is_file():
                print(f"athens: {SHARED} not found, skipped")
                return
            t = time.perf_counter()
            out = generate("net", root / "athens", seed=args.seed, net=SHARED / "all.net.xml.gz",
                           routes=SHARED / f"routes{args.athens_routes}.rou.xml.gz",
                           days=1, periods_per_day=1,
                           period_minutes=args.athens_minutes, test_days=0, warmup_s=60.0,
                           step_length=0.4, frame_dt=0.4)
            _report(out, time.perf_counter() - t, f"athens routes{args.athens_routes} seed "
                    f"{args.seed}, {args.athens_minutes} min")
        if args.downtown and (SHARED / "all.net.xml.gz").is_file():
            from lasil_pyg import stats

            n = args.athens_routes
            t = time.perf_counter()
            out = generate("downtown", root / "downtown", seed=args.seed,
                           net=SHARED / f"{n}.net.xml.gz", routes=SHARED / f"routes{n}.rou.xml.gz")
            _report(out, time.perf_counter() - t, f"downtown preset, period {n}, seed {args.seed}")
            real = SHARED.parent / "pneuma_sample" / "sample_long.csv"
            if real.is_file():
                res = {"downtown": stats.realism(stats.load_kinematics(out / "raw")),
                       "real sample": stats.realism(stats.load_kinematics(real))}
                print(stats.format_table(res))


if __name__ == "__main__":
    main()
