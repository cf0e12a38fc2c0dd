"""Raw pNEUMA parsing speed: ``read_pneuma_csv`` vs a plain ``csv``-module loop.

Writes a synthetic raw file of about ``--mb`` MB with :func:`write_pneuma_csv` in a
temporary folder, parses it with both and prints MB/s and the ratio. With
``--sample PATH`` (the 6-vehicle long-format sample, e.g.
``../shared/data/pneuma_sample/sample_long.csv``) it also converts the sample to the raw
format, reads it back and checks the values are identical.

    python benchmarks/bench_pneuma_parse.py --mb 100 \
        --sample ../shared/data/pneuma_sample/sample_long.csv

Measured (100 MB, 2 shared CPU cores under load ~6): read_pneuma_csv 45-54 MB/s, 3.7-3.9x the
csv loop (the per-line np.fromstring reader it replaced: ~11 MB/s, 1.1x).
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import numpy as np

from lasil_pyg.data.pneuma import (
    PneumaTracks,
    read_pneuma_csv,
    vehicle_type_code,
    write_pneuma_csv,
)


def synthetic_tracks(target_mb: float, seed: int = 0) -> PneumaTracks:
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


def csv_loop(path: Path) -> int:
    """The straightforward reader: csv module, float() per field, lists of frames."""
    n = 0
    with open(path, newline="") as fh:
        rows = csv.reader(fh, delimiter=";")
        next(rows)
        for row in rows:
            if row and row[-1].strip() == "":
                row = row[:-1]
            int(row[0])
            row[1].strip()
            float(row[2])
            float(row[3])
            vals = [float(v) for v in row[4:]]
            frames = [vals[i:i + 6] for i in range(0, len(vals), 6)]
            n += len(frames)
    return n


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
    back = read_pneuma_csv(write_pneuma_csv(tmp / "sample_raw.csv", tr))
    same = {n: bool(np.array_equal(getattr(back, n), getattr(tr, n)))
            for n in ("lat", "lon", "speed", "lon_acc", "lat_acc", "time", "offsets")}
    again = read_pneuma_csv(write_pneuma_csv(tmp / "sample_raw2.csv", back))
    print(f"sample: {len(uniq)} vehicles, {len(ids)} frames; raw round trip identical per "
          f"field: {same}; read(write(read)) == read: {again.equals(back)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=100.0)
    ap.add_argument("--sample", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        tr = synthetic_tracks(args.mb)
        t = time.perf_counter()
        path = write_pneuma_csv(tmp / "20181024_d1_0800_0830.csv", tr)
        t_write = time.perf_counter() - t
        mb = path.stat().st_size / 1e6
        t = time.perf_counter()
        back = read_pneuma_csv(path)
        t_ours = time.perf_counter() - t
        t = time.perf_counter()
        n = csv_loop(path)
        t_csv = time.perf_counter() - t
        assert n == back.n_points
        print(f"file: {mb:.1f} MB, {len(tr)} tracks, {tr.n_points} frames "
              f"(written in {t_write:.2f} s, {mb / t_write:.1f} MB/s)")
        print(f"read_pneuma_csv: {t_ours:.2f} s = {mb / t_ours:.1f} MB/s")
        print(f"csv-module loop: {t_csv:.2f} s = {mb / t_csv:.1f} MB/s")
        print(f"speed-up: {t_csv / t_ours:.1f}x")
        if args.sample is not None:
            sample_check(args.sample, tmp)


if __name__ == "__main__":
    main()
