"""Raw pNEUMA parsing speed: ``read_pneuma_csv`` vs a plain ``str.split`` + ``float`` loop.

Writes a synthetic raw file of about ``--mb`` MB with :func:`write_pneuma_csv` (the decimals
of the real files) in a temporary folder, then times on it, in the same process and
alternating ``--repeats`` times (the order rotating) so that load from other processes hits
all alike: the plain loop, ``read_pneuma_csv`` with its numpy decoders (``kernel=False``,
the fallback) and with the compiled kernel (``kernel=True``, when it is built), after one
untimed round of each (``--warmup``: otherwise whichever reader first grows the process to
hold two results pays the system's page zeroing for it, up to a second). It prints
MB/s, ns per field (all fields of the data lines), the ratios to the plain loop (median and
per round, wall clock and CPU time) and the load average. Both readers' values are checked
bit for bit against the exact per-line parser on the first ``--verify-mb`` MB of lines
(``--verify-mb 1e9``: the whole file) and against each other on the whole file. With
``--sample PATH`` (the 6-vehicle long-format sample, e.g.
``../shared/data/pneuma_sample/sample_long.csv``) it also converts the sample to the raw
format, reads it back with both readers and checks the values are identical.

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
    reader_kernel,
    vehicle_type_code,
    write_pneuma_csv,
)

READERS = {  # name -> (label, kernel argument of read_pneuma_csv; None: the plain loop)
    "plain": ("str.split + float loop", None),
    "numpy": ("read_pneuma_csv, numpy decoders (kernel=False)", False),
    "kernel": ("read_pneuma_csv, compiled kernel (kernel=True)", True),
}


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
    """Bit-compare ``tracks`` with the exact per-line parser on the first ``max_mb`` MB
    (returns the number of frames compared)."""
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
    for kernel in [False, True] if _built() else [False]:
        back = read_pneuma_csv(raw, kernel=kernel)
        same = {n: bool(np.array_equal(getattr(back, n).view(np.int64),
                                       getattr(tr, n).view(np.int64)))
                for n in ("lat", "lon", "speed", "lon_acc", "lat_acc", "time")}
        same["offsets"] = bool(np.array_equal(back.offsets, tr.offsets))
        again = read_pneuma_csv(write_pneuma_csv(tmp / "sample_raw2.csv", back), kernel=kernel)
        n_exact = verify_exact(raw, back, max_mb=1e9)
        print(f"sample ({'kernel' if kernel else 'numpy'} reader): {len(uniq)} vehicles, "
              f"{len(ids)} frames; raw round trip bit-identical per field: {same}; "
              f"read(write(read)) == read: {again.equals(back)}; bit-identical to the exact "
              f"parser: {n_exact} frames")


def _built() -> bool:
    """Whether the compiled kernel is built (else only the numpy decoders are run)."""
    try:
        reader_kernel(True)
    except ImportError:
        return False
    return True


def _rounds(num: list[float], den: list[float]) -> str:
    return ", ".join(f"{a / b:.2f}" for a, b in zip(num, den))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--verify-mb", type=float, default=20.0)
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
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
        names = ["plain", "numpy"] + (["kernel"] if _built() else [])
        if "kernel" not in names:
            print("compiled kernel not built: timing the numpy decoders only")
        walls: dict[str, list[float]] = {n: [] for n in names}
        cpus: dict[str, list[float]] = {n: [] for n in names}
        back: dict[str, PneumaTracks | None] = {}
        n = 0
        for r in range(-args.warmup, args.repeats):
            for name in names[r % len(names):] + names[:r % len(names)]:
                back[name] = None  # the previous result's memory is free before timing
                t, c = time.perf_counter(), time.process_time()
                if name == "plain":
                    n = plain_loop(path)
                else:
                    back[name] = read_pneuma_csv(path, kernel=READERS[name][1])
                if r >= 0:
                    walls[name].append(time.perf_counter() - t)
                    cpus[name].append(time.process_time() - c)
        ref = back["numpy"]
        assert ref is not None and n == ref.n_points
        n_fields = 6 * ref.n_points + 4 * len(ref)
        for name in names[1:]:
            n_checked = verify_exact(path, back[name], args.verify_mb)
            note = ""
            if name != "numpy":
                if not (back[name].equals(ref) and all(np.array_equal(
                        getattr(back[name], c).view(np.int64), getattr(ref, c).view(np.int64))
                        for c in HEADER[4:])):
                    raise SystemExit(f"MISMATCH: the {name} reader differs from the numpy one")
                note = f"; all {ref.n_points} frames bit-identical to the numpy reader's"
            print(f"{name}: {len(ref)} tracks, {ref.n_points} frames; first {n_checked} frames "
                  f"bit-identical to the exact parser{note}")
        for name in names:
            w = statistics.median(walls[name])
            print(f"{READERS[name][0]}: {w:.2f} s = {mb / w:.1f} MB/s = "
                  f"{w * 1e9 / n_fields:.1f} ns/field (median of {args.repeats} after "
                  f"{args.warmup} untimed; CPU {statistics.median(cpus[name]):.2f} s)")
        for name in names[1:]:  # wall: ratio of the medians; CPU: median of the rounds
            ratio = statistics.median(walls["plain"]) / statistics.median(walls[name])
            cpu = statistics.median(a / b for a, b in zip(cpus["plain"], cpus[name]))
            print(f"{name} vs plain loop: {ratio:.2f}x wall (rounds "
                  f"{_rounds(walls['plain'], walls[name])}), {cpu:.2f}x CPU time (rounds "
                  f"{_rounds(cpus['plain'], cpus[name])})")
        print(f"{n_fields} fields; load average after: {os.getloadavg()[0]:.2f} (1 min), "
              f"{os.getloadavg()[1]:.2f} (5 min) on {os.cpu_count()} CPUs")
        if args.sample is not None:
            sample_check(args.sample, tmp)


if __name__ == "__main__":
    main()
