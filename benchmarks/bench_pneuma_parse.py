"""Raw pNEUMA parsing speed: ``read_pneuma_csv`` vs a plain ``str.split`` + ``float`` loop.

Writes a synthetic raw file of about ``--mb`` MB with :func:`write_pneuma_csv` (the decimals
of the real files) in a temporary folder, then times both readers on it in the same
process, alternating ``--repeats`` times so that load from other processes hits both alike,
and prints MB/s, the ratio (median and per pair, wall clock and CPU time) and the load
average. The values are checked bit for bit against the exact per-line parser on the first
``--verify-mb`` MB of lines. With ``--sample PATH`` (the 6-vehicle long-format sample, e.g.
``../shared/data/pneuma_sample/sample_long.csv``) it also converts the sample to the raw
format, reads it back and checks the values are identical.

    python benchmarks/bench_pneuma_parse.py --mb 400 --repeats 3 \
        --sample ../shared/data/pneuma_sample/sample_long.csv

The baseline is the loop anyone would write first: ``line.split(";")``, ``int``/``float``
of the fixed fields and a list of ``float`` per frame field (nothing kept, no frames built),
so the ratio is against the cheapest pure-Python reading, not against the ``csv`` module.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from lasil_pyg.data.pneuma import (
    HEADER,
    PneumaTracks,
    _parse_line,
    read_pneuma_csv,
    vehicle_type_code,
    write_pneuma_csv,
)


def synthetic_tracks(target_mb: float, seed: int = 0) -> PneumaTracks:
    """Tracks whose raw file is about ``target_mb`` MB (values like Athens, 0.04 s frames)."""
    rng = np.random.default_rng(seed)
    n_points = int(target_mb * 1e6 / 56)  # ~56 bytes per frame group
    n = max(1, n_points // 2500)
    lens = rng.integers(500, 4500, n)
    lens = np.maximum(1, (lens * n_points / lens.sum()).astype(np.int64))
    offsets = np.concatenate([[0], np.cumsum(lens)])
    p = int(offsets[-1])
    start = rng.integers(0, 10000, n)
    time_ = np.concatenate([(s + np.arange(k)) * 0.04 for s, k in zip(start, lens)])
    return PneumaTracks(
        track_id=np.arange(1, n + 1), vtype=rng.integers(0, 6, n),
        traveled_d=rng.uniform(0, 900, n), avg_speed=rng.uniform(0, 50, n), offsets=offsets,
        lat=37.98 + rng.normal(0, 0.005, p), lon=23.73 + rng.normal(0, 0.005, p),
        speed=rng.uniform(0, 60, p), lon_acc=rng.normal(0, 1, p), lat_acc=rng.normal(0, 1, p),
        time=time_,
    )


def plain_loop(path: Path) -> int:
    """The baseline: ``str.split`` and ``float`` per field; returns the number of frames."""
    n = 0
    with open(path) as fh:
        next(fh)
        for line in fh:
            parts = line.split(";")
            if parts[-1].strip() == "":
                parts.pop()
            int(parts[0])
            parts[1].strip()
            float(parts[2])
            float(parts[3])
            vals = [float(v) for v in parts[4:]]
            n += len(vals) // 6
    return n


def verify_exact(path: Path, tracks: PneumaTracks, max_mb: float) -> int:
    """Bit-compare ``tracks`` with the exact per-line parser on the first ``max_mb`` MB."""
    ref = []
    size = 0
    with open(path, encoding="utf-8", newline="") as fh:
        next(fh)
        for line in fh:
            if size > max_mb * 1e6:
                break
            size += len(line)
            ref.append(_parse_line(line.rstrip("\r\n"))[4])
    pts = np.concatenate(ref)
    got = np.stack([getattr(tracks, n)[:len(pts)] for n in HEADER[4:]], axis=1)
    if not np.array_equal(got.view(np.int64), pts.view(np.int64)):
        raise SystemExit("MISMATCH: read_pneuma_csv differs from the exact parser")
    return len(pts)


def sample_check(sample: Path, tmp: Path) -> None:
    data = np.genfromtxt(sample, delimiter=",", names=True)
    ids = data["id"].astype(np.int64)
    order = np.lexsort((data["frame"], ids))
    data, ids = data[order], ids[order]
    uniq, first = np.unique(ids, return_index=True)
    offsets = np.concatenate([first, [len(ids)]]).astype(np.int64)
    tr = PneumaTracks(
        track_id=uniq, vtype=np.full(len(uniq), vehicle_type_code("Car")),
        traveled_d=np.zeros(len(uniq)), avg_speed=np.zeros(len(uniq)), offsets=offsets,
        lat=data["lat"], lon=data["lon"], speed=data["v"], lon_acc=data["a_x"],
        lat_acc=data["a_y"], time=data["frame"],
    )
    raw = write_pneuma_csv(tmp / "sample_raw.csv", tr)
    back = read_pneuma_csv(raw)
    same = {n: bool(np.array_equal(getattr(back, n), getattr(tr, n)))
            for n in ("lat", "lon", "speed", "lon_acc", "lat_acc", "time", "offsets")}
    again = read_pneuma_csv(write_pneuma_csv(tmp / "sample_raw2.csv", back))
    n_exact = verify_exact(raw, back, max_mb=1e9)
    print(f"sample: {len(uniq)} vehicles, {len(ids)} frames; raw round trip identical per "
          f"field: {same}; read(write(read)) == read: {again.equals(back)}; "
          f"bit-identical to the exact parser: {n_exact} frames")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--verify-mb", type=float, default=20.0)
    ap.add_argument("--sample", type=Path, default=None)
    ap.add_argument("--tmp", type=Path, default=None, help="folder for the file (default /tmp)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=args.tmp) as d:
        tmp = Path(d)
        tr = synthetic_tracks(args.mb)
        t = time.perf_counter()
        path = write_pneuma_csv(tmp / "20181024_d1_0800_0830.csv", tr)
        t_write = time.perf_counter() - t
        del tr
        mb = path.stat().st_size / 1e6
        print(f"file: {mb:.1f} MB (written in {t_write:.1f} s); load average before: "
              f"{os.getloadavg()[0]:.2f}")
        walls: dict[str, list[float]] = {"ours": [], "plain": []}
        cpus: dict[str, list[float]] = {"ours": [], "plain": []}
        back = None
        for _ in range(args.repeats):
            for name in ("ours", "plain"):
                t, c = time.perf_counter(), time.process_time()
                if name == "ours":
                    back = None
                    back = read_pneuma_csv(path)
                else:
                    n = plain_loop(path)
                walls[name].append(time.perf_counter() - t)
                cpus[name].append(time.process_time() - c)
        assert back is not None and n == back.n_points
        n_checked = verify_exact(path, back, args.verify_mb)
        print(f"{len(back)} tracks, {back.n_points} frames; first {n_checked} frames "
              f"bit-identical to the exact parser")
        for name, label in (("ours", "read_pneuma_csv"), ("plain", "str.split + float loop")):
            w = statistics.median(walls[name])
            print(f"{label}: {w:.2f} s = {mb / w:.1f} MB/s (median of {args.repeats}; "
                  f"CPU {statistics.median(cpus[name]):.2f} s)")
        pairs = [p / o for p, o in zip(walls["plain"], walls["ours"])]
        cpu_pairs = [p / o for p, o in zip(cpus["plain"], cpus["ours"])]
        ratio = statistics.median(walls["plain"]) / statistics.median(walls["ours"])
        pair_s = ", ".join(f"{r:.2f}" for r in pairs)
        print(f"ratio vs plain loop: {ratio:.2f}x wall (pairs {pair_s}), "
              f"{statistics.median(cpu_pairs):.2f}x CPU time "
              f"(pairs {', '.join(f'{r:.2f}' for r in cpu_pairs)})")
        print(f"load average after: {os.getloadavg()[0]:.2f} (1 min), "
              f"{os.getloadavg()[1]:.2f} (5 min) on {os.cpu_count()} CPUs")
        if args.sample is not None:
            sample_check(args.sample, tmp)


if __name__ == "__main__":
    main()
