"""Benchmark of :class:`lasil_pyg.roads.network.RoadNetwork`: load time and surface queries.

Run by hand::

    python benchmarks/bench_roads.py [--net ../shared/data/athens/all.net.xml.gz] \
        [--sizes 1000 10000]

Measures on the given net (default: the Athens net when present) and on a ``netgenerate``
grid: parse time cold (no disk cache) and from the pickle cache, surface build cold and
cached, and points/s of ``distance_to_road`` and ``project_to_road`` for two point
distributions: "road" (lane centre points + 1.5 m Gaussian noise, like planned vehicle
positions) and "uniform" (uniform in the network's bounding box, mostly off-road), with the
exact shapely path without the inside raster as the reference. ``nearest_edge`` (the edge
assignment of the long-term metrics) is timed against the lane-polygon tree alone, on "lane"
points (every metre along the normal lanes' centre lines + 0.5 m noise, like recorded vehicle
positions) and the two sets
above, with the share answered from the edge-cell index and a check that edges and
distances are identical; the cell index's build time is printed cold and cached.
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

    def tree_nearest_edge(p):  # reference: every point through the lane-polygon tree
        import shapely

        tree, lane_of = net._lane_polygon_tree(False)
        res, dist = tree.query_nearest(shapely.points(p), return_distance=True,
                                       all_matches=False)
        edge, d = np.full(len(p), -1, np.int32), np.full(len(p), np.inf)
        edge[res[0]], d[res[0]] = net.lane_edge[lane_of[res[1]]], dist
        return edge, d

    # points every metre along the normal lanes' centre lines (the shape vertices alone sit
    # at the lane ends, next to the junctions)
    along = []
    for k in np.flatnonzero(net.lane_edge >= 0):
        sh = np.asarray(net.lane_shape[k], np.float64)
        if len(sh) < 2:
            continue
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(sh, axis=0), axis=1))])
        t = np.arange(0.0, cum[-1], 1.0)
        along.append(np.stack([np.interp(t, cum, sh[:, 0]), np.interp(t, cum, sh[:, 1])], 1))
    along = np.concatenate(along)
    for f in cache.glob("roadedgecells-*.npz"):
        f.unlink()
    net._edge_cell_index = None
    t = time.perf_counter()
    cells, _ = net._edge_cells()
    c_cold = time.perf_counter() - t
    net._edge_cell_index = None
    t = time.perf_counter()
    net._edge_cells()
    c_warm = time.perf_counter() - t
    print(f"edge cells ({len(cells):,}): build {c_cold:.3f} s, cached {c_warm:.3f} s")
    def points(kind: str, n: int) -> np.ndarray:
        """``n`` test points of one distribution (see the module docstring)."""
        if kind == "lane":
            return along[rng.integers(0, len(along), n)] + rng.normal(0, 0.5, (n, 2))
        if kind == "road":
            return centres[rng.integers(0, len(centres), n)] + rng.normal(0, 1.5, (n, 2))
        return np.stack([rng.uniform(xmin, xmax, n), rng.uniform(ymin, ymax, n)], 1)

    for n in sizes:
        for kind in ("lane", "road", "uniform"):
            p = points(kind, n)
            reps = 3 if n <= 10_000 else 1
            te = _timeit(lambda p=p: net.nearest_edge(p), reps)
            tr = _timeit(lambda p=p: tree_nearest_edge(p), reps)
            same = all(np.array_equal(a, b) for a, b in zip(net.nearest_edge(p),
                                                           tree_nearest_edge(p)))
            hit = float(np.isin(surf.cell_index(p), cells).mean())
            print(f"N={n:>6} {kind:>7} nearest_edge {n / te:11,.0f} pts/s ({te * 1e3:7.1f} ms; "
                  f"{hit:5.1%} from cells), tree only {n / tr:11,.0f} pts/s: {tr / te:.1f}x, "
                  f"identical {same}")
    for n in sizes:
        for kind in ("road", "uniform"):
            p = points(kind, n)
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
