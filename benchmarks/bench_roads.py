"""Benchmark of :class:`lasil_pyg.roads.network.RoadNetwork`: load time and surface queries.

Run by hand::

    python benchmarks/bench_roads.py [--net ../shared/data/athens/all.net.xml.gz] \
        [--sizes 1000 10000]

Measures on the given net (default: the Athens net when present) and on a ``netgenerate``
grid: parse time cold (no disk cache) and from the pickle cache, surface build cold and
cached, and points/s of ``distance_to_road`` and ``project_to_road`` for two point
distributions: "road" (lane centre points + 1.5 m Gaussian noise, like planned vehicle
positions) and "uniform" (uniform in the network's bounding box, mostly off-road), with the
exact shapely path without the inside raster as the reference.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _grid_net(tmp: Path) -> Path:
    import sumolib

    out = tmp / "grid.net.xml"
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "10",
                    "--grid.length", "200", "--default.lanenumber", "2", "--tls.guess", "true",
                    "-o", str(out)], check=True, capture_output=True)
    return out


def _timeit(fn, repeat: int = 3) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def bench(path: Path, sizes: list[int], cache: Path) -> None:
    from lasil_pyg.roads import network as rn

    print(f"== {path}")
    os.environ["LASIL_PYG_CACHE"] = str(cache)
    for f in cache.glob("road*.pkl"):
        f.unlink()
    rn._MEMO.clear()
    t = time.perf_counter()
    net = rn.RoadNetwork.load(path)
    t_cold = time.perf_counter() - t
    t = time.perf_counter()
    surf = net.surface
    s_cold = time.perf_counter() - t
    rn._MEMO.clear()
    t = time.perf_counter()
    net = rn.RoadNetwork.load(path)
    t_warm = time.perf_counter() - t
    t = time.perf_counter()
    surf = net.surface
    s_warm = time.perf_counter() - t
    t = time.perf_counter()
    rn.RoadNetwork.load(path)
    t_memo = time.perf_counter() - t
    print(f"{net}")
    print(f"load: cold parse {t_cold:.3f} s, pickle cache {t_warm:.3f} s, memo {t_memo*1e6:.0f} us")
    print(f"surface ({len(surf.polys)} pieces, raster {surf.raster.shape}, "
          f"{surf.raster.mean():.1%} certainly-inside cells): build {s_cold:.3f} s, "
          f"cached {s_warm:.3f} s")

    rng = np.random.default_rng(0)
    centres = np.concatenate([s for s in net.lane_shape if len(s)])
    xmin, ymin, xmax, ymax = net.bounds

    def exact_project(p):  # reference: the same exact geometry for every point, no raster
        out = p.copy()
        o = np.flatnonzero(~surf.contains(p))
        out[o] = surf.nearest_boundary(p[o])[0]
        return out

    for n in sizes:
        for kind in ("road", "uniform"):
            if kind == "road":
                p = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 1.5, (n, 2))
            else:
                p = np.stack([rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)], 1)
            reps = 3 if n <= 10_000 else 1
            td = _timeit(lambda p=p: net.distance_to_road(p), reps)
            tp = _timeit(lambda p=p: net.project_to_road(p), reps)
            tx = _timeit(lambda p=p: exact_project(p), reps)
            off = float((net.distance_to_road(p) > 0).mean())
            print(f"N={n:>6} {kind:>7} ({off:5.1%} off-road): distance {n / td:11,.0f} pts/s "
                  f"({td * 1e3:7.1f} ms), project {n / tp:11,.0f} pts/s ({tp * 1e3:7.1f} ms), "
                  f"exact-only project {n / tx:11,.0f} pts/s (raster speed-up {tx / tp:.1f}x)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(__file__).resolve().parents[1] / ".." / "shared/data/athens/all.net.xml.gz"
    parser.add_argument("--net", type=Path, default=default.resolve())
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nets = [args.net] if args.net.is_file() else []
        if not nets:
            print(f"(no {args.net}; grid only)")
        nets.append(_grid_net(tmp))
        for net in nets:
            bench(net, args.sizes, tmp / "cache")
    return 0


if __name__ == "__main__":
    sys.exit(main())
