"""Time of ``lasil-pyg prepare`` per period and its projection to the full pNEUMA size.

Usage::

    python benchmarks/bench_prepare.py DATA [--workers 2] [--out /tmp/bench_cache]
                                            [--lights-from-net]

``DATA`` is a ``lasil-pyg synth`` output (e.g. the Athens network with the real test-day
demand: ``lasil-pyg synth --preset net --net ../shared/data/athens/15.net.xml.gz --routes
../shared/data/athens/routes15.rou.xml.gz ...``). The cache is written from scratch. The
projection scales the measured CPU time per track to pNEUMA's ~500,000 trajectories in ~20
periods on ``--workers`` cores (files are independent, so the work parallelises over files);
the goal is under 30 minutes on 2 cores. The raw-file parse time is measured separately, as
real pNEUMA files hold 25 Hz frames (10x the rows of a 0.4 s synthetic file); the projection
scales the parse share by the frame-rate ratio given with ``--parse-scale``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

PNEUMA_TRACKS = 500_000
PNEUMA_PERIODS = 20
GOAL_S = 30 * 60


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/lasil_bench_prepare"))
    ap.add_argument("--lights-from-net", action="store_true")
    ap.add_argument("--parse-scale", type=float, default=None,
                    help="raw rows per track of real pNEUMA / of DATA (default: from the "
                         "frame_dt in DATA's manifest, 0.04 s real)")
    args = ap.parse_args(argv)
    from lasil_pyg.data.pneuma import read_pneuma_csv
    from lasil_pyg.data.prepare import prepare

    if args.out.exists():
        shutil.rmtree(args.out)
    raw = sorted((args.data / "raw").glob("*.csv"))
    t0 = time.process_time()
    n_raw = 0
    for f in raw:
        n_raw += len(read_pneuma_csv(f, strict=False))
    t_parse = time.process_time() - t0
    t0 = time.perf_counter()
    m = prepare(args.data / "raw", args.data / "network.net.xml", args.out,
                workers=args.workers, lights_from_net=args.lights_from_net, progress=False)
    wall = time.perf_counter() - t0
    # CPU time of the workers (the machine may be shared: wall time there is inflated)
    cpu = sum(m.extra["cpu_seconds_per_period"].values())
    n_veh = sum(p.n_vehicles for p in m.periods)
    scale = args.parse_scale
    if scale is None:
        meta = json.loads((args.data / "manifest.json").read_text()) \
            if (args.data / "manifest.json").is_file() else {}
        frame_dt = float(meta.get("settings", {}).get("frame_dt", 0.04))
        scale = frame_dt / 0.04
    per_track = cpu / max(n_raw, 1)
    parse_per_track = t_parse / max(n_raw, 1)
    projected_cpu = PNEUMA_TRACKS * (per_track + (scale - 1.0) * parse_per_track)
    projected_wall = projected_cpu / max(args.workers, 1)
    print(f"{args.data}: {len(raw)} periods, {n_raw} raw tracks, {n_veh} kept vehicles")
    for pid, s in m.extra["seconds_per_period"].items():
        n = next(p.n_vehicles for p in m.periods if p.period_id == pid)
        c = m.extra["cpu_seconds_per_period"][pid]
        print(f"  {pid}: {s:.1f} s wall, {c:.1f} s CPU for {n} vehicles")
    print(f"prepare wall {wall:.1f} s with {args.workers} workers; worker CPU {cpu:.1f} s "
          f"= {1000 * per_track:.2f} ms per track (parse alone {1000 * parse_per_track:.2f} ms)")
    print(f"dropped: {m.dropped}")
    if "matching" in m.extra:
        print(f"matching vs ground truth: {m.extra['matching']}")
    if "lights_accuracy" in m.extra:
        print(f"light state accuracy: {m.extra['lights_accuracy']:.3f}")
        from lasil_pyg.roads.schedule import LightSchedule

        for pid in sorted(m.extra["seconds_per_period"]):
            d = args.out / "periods" / pid
            acc = json.loads((d / "summary.json").read_text()).get("lights_accuracy")
            lights = LightSchedule.load(d / "lights.npz")
            print(f"  {pid}: light state accuracy {acc:.3f}, {int(lights.has_light.sum())} "
                  f"approaches estimated, {int(lights.unknown.sum())} unknown (no estimate "
                  "at their junction)")
    print(f"projection to pNEUMA ({PNEUMA_TRACKS} tracks in {PNEUMA_PERIODS} periods, parse "
          f"x{scale:.0f} for 25 Hz rows): {projected_cpu / 60:.1f} CPU-min, "
          f"{projected_wall / 60:.1f} min on {args.workers} cores "
          f"(goal {GOAL_S / 60:.0f} min: {'met' if projected_wall < GOAL_S else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
