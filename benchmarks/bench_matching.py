"""Map-matching accuracy and speed on a synthetic dataset, against LeuvenMapMatching.

Usage::

    python benchmarks/bench_matching.py DATA [--max-tracks 500] [--leuven 100]

``DATA`` is a ``lasil-pyg synth`` output directory (``raw/``, ``network.net.xml``,
``ground_truth/``). Tracks are resampled to 0.4 s in network coordinates; the matched route
is compared with the ground-truth edges the SUMO vehicle drove during the recording window:
edge-level precision ``|pred & true| / |pred|`` and recall ``|pred & true| / |true|``,
summed over tracks. ``--leuven N`` runs LeuvenMapMatching (``pip install
leuvenmapmatching``; benchmark only, not a dependency) on the first N of the same tracks,
on a graph of the SUMO edge centre lines (one node per shape vertex, junctions joined by
the network's connections), at the same 0.4 s sampling; LASIL's pipeline ran it at 25 Hz,
which is 10x more observations, so the ratio reported here is conservative.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def load_tracks(data: Path, net, max_tracks: int, min_steps: int = 5):
    from lasil_pyg.data.pneuma import read_pneuma_csv, resample_tracks

    tracks, truth = [], []
    for raw in sorted((data / "raw").glob("*.csv")):
        gt = json.loads((data / "ground_truth" / f"{raw.stem}.routes.json").read_text())
        gt = gt.get("tracks", gt)
        t = read_pneuma_csv(raw, strict=False)  # bad lines are skipped (prepare counts them)
        x, y = net.geo.lonlat_to_xy(t.lon, t.lat)
        off, _, xy = resample_tracks(t.offsets, t.time, np.stack([x, y], 1))
        for i in range(len(t)):
            if off[i + 1] - off[i] < min_steps:
                continue
            edges = gt[str(int(t.track_id[i]))]["edges"]
            tracks.append(xy[off[i]:off[i + 1]])
            truth.append([net.edge_index[e] for e in edges if e in net.edge_index])
            if len(tracks) >= max_tracks:
                return tracks, truth
    return tracks, truth


def prf(pred, truth):
    tp = sum(len(set(p) & set(t)) for p, t in zip(pred, truth))
    fp = sum(len(set(p) - set(t)) for p, t in zip(pred, truth))
    fn = sum(len(set(t) - set(p)) for p, t in zip(pred, truth))
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1)


def leuven_matcher(net):
    from leuvenmapmatching.map.inmem import InMemMap

    m = InMemMap("sumo", use_latlon=False, use_rtree=True, index_edges=True)
    sizes = np.array([len(s) for s in net.edge_shape])
    base = np.concatenate([[0], np.cumsum(sizes)])
    node_edge = np.repeat(np.arange(len(sizes)), sizes)
    for e, shape in enumerate(net.edge_shape):
        for k, p in enumerate(shape):
            m.add_node(int(base[e] + k), (float(p[0]), float(p[1])))
        for k in range(len(shape) - 1):
            m.add_edge(int(base[e] + k), int(base[e] + k + 1))
    for a, b in zip(net.conn_from_edge, net.conn_to_edge):
        m.add_edge(int(base[a + 1] - 1), int(base[b]))
    return m, node_edge


def leuven_match(lmap_edge, xy):
    lmap, node_edge = lmap_edge
    from leuvenmapmatching.matcher.distance import DistanceMatcher

    matcher = DistanceMatcher(lmap, max_dist=60, max_dist_init=30, obs_noise=4,
                              obs_noise_ne=10, dist_noise=10, non_emitting_states=True,
                              max_lattice_width=8)
    matcher.match([tuple(p) for p in xy])
    route = []
    for mt in matcher.lattice_best:
        e1 = int(node_edge[mt.edge_m.l1])
        e2 = int(node_edge[mt.edge_m.l2]) if mt.edge_m.l2 is not None else e1
        # a junction link (last vertex of a -> first of b) belongs to both; keep order
        for e in (e1, e2):
            if not route or route[-1] != e:
                route.append(e)
    return route


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--max-tracks", type=int, default=500)
    ap.add_argument("--leuven", type=int, default=0, help="tracks for LeuvenMapMatching")
    args = ap.parse_args(argv)
    from lasil_pyg.roads.matching import MapMatcher
    from lasil_pyg.roads.network import RoadNetwork

    net = RoadNetwork.load(args.data / "network.net.xml")
    tracks, truth = load_tracks(args.data, net, args.max_tracks)
    steps = sum(len(t) for t in tracks)
    print(f"{args.data}: {len(tracks)} tracks, {steps} steps of 0.4 s, net {net}")
    t0 = time.perf_counter()
    matcher = MapMatcher(net)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = []
    for c in range(0, len(tracks), 512):
        res += matcher.match_many(tracks[c:c + 512])
    t_match = time.perf_counter() - t0
    p, r = prf([x.route for x in res], truth)
    exact = np.mean([x.route == t for x, t in zip(res, truth)])
    print(f"lasil_pyg MapMatcher: build {t_build:.2f} s, match {t_match:.2f} s = "
          f"{len(tracks) / t_match:.1f} tracks/s; edge precision {p:.4f} recall {r:.4f}; "
          f"exact routes {exact:.3f}")
    if args.leuven:
        try:
            lmap = leuven_matcher(net)
        except ImportError:
            print("leuvenmapmatching not installed (pip install leuvenmapmatching)")
            return 0
        n = min(args.leuven, len(tracks))
        t0 = time.perf_counter()
        lroutes = []
        for xy in tracks[:n]:
            try:
                lroutes.append(leuven_match(lmap, xy))
            except Exception as err:  # noqa: BLE001 - count failures, keep benchmarking
                print(f"  leuven failed on a track: {err}", file=sys.stderr)
                lroutes.append([])
        t_l = time.perf_counter() - t0
        lp, lr = prf(lroutes, truth[:n])
        ours_p, ours_r = prf([x.route for x in res[:n]], truth[:n])
        t0 = time.perf_counter()
        matcher.match_many(tracks[:n])
        t_ours = time.perf_counter() - t0
        print(f"leuvenmapmatching on the first {n}: {n / t_l:.2f} tracks/s; edge precision "
              f"{lp:.4f} recall {lr:.4f}")
        print(f"lasil_pyg on the same {n}: {n / t_ours:.1f} tracks/s; precision {ours_p:.4f} "
              f"recall {ours_r:.4f}; speed ratio {t_l / t_ours:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
