"""``lasil-pyg stats``: the realism table of a folder of pNEUMA-format trajectories.

Reads every ``*.csv`` of ``RAW_DIR`` (or one file; a ``lasil-pyg synth`` output folder is
read from its ``raw/``) and prints, overall and per vehicle type: track counts, track
durations (s) and lengths (m), speed quantiles p10/p50/p90 (m/s), the stopped share (speed
below ``--stop-speed``, default 0.5 m/s), the acceleration std and |acceleration| p90
(m/s^2), the jerk std and |jerk| p50/p90 (m/s^3). With ``--against OTHER`` the same table of
another folder is printed side by side (e.g. real pNEUMA next to synthetic data).

Kinematics come from *positions*, not from the files' speed columns, so that every source
is measured the same way: each track is linearly interpolated onto the grid ``t = k * dt``
(``--dt``, default 0.4 s), projected to local metres (equirectangular on the WGS84
ellipsoid around the file's mean latitude), and speed, acceleration and jerk are first,
second and third finite differences at ``dt``. Quantiles and stds pool all samples (they
are time-weighted, not per-vehicle averages). Track lengths are the summed grid steps
(position noise makes them slightly longer than the driven path).

Two file formats are accepted, told apart by their first line:

- raw pNEUMA (``track_id; type; traveled_d; ...``), read with
  :func:`lasil_pyg.data.pneuma.read_pneuma_csv` (the same rules and errors as ``prepare``);
- the long format ``id,frame,lon,lat[,...]`` (one row per frame; ``frame`` = time in s;
  an optional ``type`` column with pNEUMA or SUMO type names), e.g. the published pNEUMA
  sample ``id,frame,lon,lat,v,a_x,a_y``. Without a ``type`` column tracks are ``unknown``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lasil_pyg import validation as V
from lasil_pyg.features import VEHICLE_TYPES

UNKNOWN_TYPE = -1
"""Type code of tracks whose file names no type (long format without a ``type`` column)."""

_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3
LONG_REQUIRED: tuple[str, ...] = ("id", "frame", "lon", "lat")
"""Columns a long-format file must have (any order; others are ignored, except ``type``)."""


def type_name(code: int) -> str:
    """Type code (index into ``VEHICLE_TYPES`` or :data:`UNKNOWN_TYPE`) -> name."""
    return "unknown" if code == UNKNOWN_TYPE else VEHICLE_TYPES[code]


# --------------------------------------------------------------------------- reading

@dataclass
class Tracks:
    """Tracks of one file in local metres: ``offsets`` [V+1], ``vtype`` [V] int8 (-1 unknown),
    per point ``time`` (s), ``x``, ``y`` (m); ``source``: the file."""

    offsets: np.ndarray
    vtype: np.ndarray
    time: np.ndarray
    x: np.ndarray
    y: np.ndarray
    source: str = ""

    def __len__(self) -> int:
        return len(self.vtype)


def lonlat_to_local(lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 degrees -> metres east/north of the points' mean (equirectangular, ellipsoidal
    radii at the mean latitude: < 0.05 % scale error over a few km)."""
    lon = np.asarray(lon, dtype=np.float64)
    lat = np.asarray(lat, dtype=np.float64)
    if len(lat) == 0:
        return np.empty(0), np.empty(0)
    lat0, lon0 = float(np.mean(lat)), float(np.mean(lon))
    s = np.sin(np.radians(lat0))
    w = np.sqrt(1.0 - _WGS84_E2 * s * s)
    r_north = _WGS84_A * (1.0 - _WGS84_E2) / w ** 3  # meridional radius of curvature
    r_east = _WGS84_A / w * np.cos(np.radians(lat0))  # prime vertical radius x cos(lat)
    return np.radians(lon - lon0) * r_east, np.radians(lat - lat0) * r_north


def file_format(path: Path) -> str:
    """``"raw"`` or ``"long"`` from the first line of ``path``; raises ``ValueError``."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        head = fh.readline().strip()
    cols = [c.strip().lower() for c in head.split(";")]
    if cols and cols[0] == "track_id":
        return "raw"
    cols = [c.strip().lower() for c in head.split(",")]
    if all(c in cols for c in LONG_REQUIRED):
        return "long"
    raise ValueError(f"{path}:1: not a pNEUMA file: the header {head[:80]!r} is neither the "
                     "raw one ('track_id; type; traveled_d; ...') nor the long format "
                     f"({','.join(LONG_REQUIRED)}[,...])")


def read_raw(path: Path, strict: bool = True) -> Tracks:
    """A raw pNEUMA file through the package reader -> :class:`Tracks`."""
    from lasil_pyg.data.pneuma import read_pneuma_csv

    tr = read_pneuma_csv(path, strict=strict)
    x, y = lonlat_to_local(tr.lon, tr.lat)
    return Tracks(offsets=tr.offsets, vtype=tr.vtype.astype(np.int8), time=tr.time, x=x, y=y,
                  source=str(path))


def _long_line_error(path: Path, cols: list[str], need: dict[str, int]) -> str:
    """Slow path after the fast parse failed: ``"FILE:LINE: field F (name): ..."``."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        fh.readline()
        for lineno, line in enumerate(fh, start=2):
            if not line.strip():
                continue
            parts = line.rstrip("\r\n").split(",")
            if len(parts) != len(cols):
                return f"{path}:{lineno}: {len(parts)} fields, the header names {len(cols)}"
            for name, j in need.items():
                try:
                    float(parts[j])
                except ValueError:
                    return (f"{path}:{lineno}: field {j + 1} ({name}): not a number: "
                            f"{parts[j].strip()!r}")
    return f"{path}: unparsable rows"


def read_long(path: Path) -> Tracks:
    """A long-format file (``id,frame,lon,lat[,type,...]``, see the module doc) -> Tracks.

    Rows may come in any order; they are grouped by ``id`` and sorted by ``frame``.
    Raises ``ValueError("FILE:LINE: field F (name): ...")`` on a malformed row, a non-finite
    value, a latitude/longitude out of range or a frame repeated within an id.
    """
    from lasil_pyg.data.pneuma import vehicle_type_code

    with open(path, encoding="utf-8", errors="replace") as fh:
        cols = [c.strip().lower() for c in fh.readline().strip().split(",")]
    need = {name: cols.index(name) for name in LONG_REQUIRED}
    try:
        num = np.loadtxt(path, delimiter=",", skiprows=1, usecols=list(need.values()),
                         dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        raise ValueError(_long_line_error(path, cols, need)) from None
    # line number of every data row (blank lines are skipped by loadtxt)
    with open(path, "rb") as fh:
        blank = [not ln.strip() for ln in fh.read().split(b"\n")[1:]]
    lines = np.flatnonzero(~np.asarray(blank, dtype=bool))[:len(num)] + 2
    tid, t, lon, lat = (num[:, i] for i in range(4))
    bad = ~np.isfinite(num)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"{path}:{lines[r]}: field {need[LONG_REQUIRED[c]] + 1} "
                         f"({LONG_REQUIRED[c]}): {float(num[r, c])!r}")
    for name, vals, lim in (("lat", lat, 90.0), ("lon", lon, 180.0)):
        out = np.abs(vals) > lim
        if out.any():
            r = int(np.argmax(out))
            raise ValueError(f"{path}:{lines[r]}: field {need[name] + 1} ({name}): "
                             f"{float(vals[r])!r} is not a WGS84 {name} in degrees")
    if "type" in cols:
        names = np.loadtxt(path, delimiter=",", skiprows=1, usecols=[cols.index("type")],
                           dtype=str, ndmin=1, comments=None)
        uniq, inv = np.unique(np.char.strip(names), return_inverse=True)
        codes = np.empty(len(uniq), dtype=np.int8)
        for i, u in enumerate(uniq):
            try:
                codes[i] = vehicle_type_code(str(u))
            except KeyError:
                r = int(np.argmax(inv == i))
                raise ValueError(f"{path}:{lines[r]}: field {cols.index('type') + 1} (type): "
                                 f"unknown vehicle type {str(u)!r}") from None
        ptype = codes[inv]
    else:
        ptype = np.full(len(num), UNKNOWN_TYPE, dtype=np.int8)
    order = np.lexsort((t, tid))
    tid, t, lon, lat, ptype, lines = (a[order] for a in (tid, t, lon, lat, ptype, lines))
    same = tid[1:] == tid[:-1]
    dup = same & (t[1:] == t[:-1])
    if dup.any():
        r = int(np.argmax(dup)) + 1
        raise ValueError(f"{path}:{lines[r]}: field {need['frame'] + 1} (frame): frame "
                         f"{float(t[r])!r} of id {tid[r]:g} repeated (also on line {lines[r - 1]})")
    start = np.flatnonzero(np.concatenate([[True], ~same])) if len(tid) else np.empty(0, int)
    offsets = np.append(start, len(tid)).astype(np.int64)
    x, y = lonlat_to_local(lon, lat)
    return Tracks(offsets=offsets, vtype=ptype[start].astype(np.int8), time=t, x=x, y=y,
                  source=str(path))


def csv_files(path: str | Path) -> list[Path]:
    """The files ``path`` stands for: itself, its ``*.csv`` or those of its ``raw/``."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such file or folder")
    files = sorted(path.glob("*.csv"))
    if not files and (path / "raw").is_dir():
        files = sorted((path / "raw").glob("*.csv"))
    if not files:
        raise ValueError(f"{path}: no *.csv files (nor in {path / 'raw'})")
    return files


# --------------------------------------------------------------------------- kinematics

@dataclass
class Kinematics:
    """Pooled samples of one or more files at grid spacing ``dt``.

    ``speed`` [S] (m/s) with ``speed_type``, ``acc`` [A] (m/s^2) with ``acc_type``, ``jerk``
    [J] (m/s^3) with ``jerk_type``; per track ``track_type``, ``duration`` (s, first to last
    recorded time) and ``length`` (m, summed grid steps); ``n_points`` recorded frames,
    ``frame_dt`` median frame spacing of each file, ``files`` read.
    """

    dt: float
    speed: np.ndarray
    speed_type: np.ndarray
    acc: np.ndarray
    acc_type: np.ndarray
    jerk: np.ndarray
    jerk_type: np.ndarray
    track_type: np.ndarray
    duration: np.ndarray
    length: np.ndarray
    n_points: int = 0
    frame_dt: list[float] = field(default_factory=list)
    files: list[str] = field(default_factory=list)


def kinematics(tracks: Tracks, dt: float = 0.4) -> Kinematics:
    """Speed, acceleration and jerk from positions on the grid ``t = k * dt`` (vectorised)."""
    from lasil_pyg.data.pneuma import resample_tracks

    off = np.asarray(tracks.offsets, dtype=np.int64)
    n = len(off) - 1
    lens = np.diff(off)
    has = lens > 0
    t_first = tracks.time[np.minimum(off[:-1], max(len(tracks.time) - 1, 0))] if n else off[:0]
    t_last = tracks.time[np.maximum(off[1:] - 1, 0)] if n else off[:0]
    duration = np.where(has, t_last - t_first, 0.0).astype(np.float64)
    gaps = np.diff(tracks.time)
    within = np.ones(len(gaps), dtype=bool)
    within[off[1:-1] - 1] = False
    frame_dt = float(np.median(gaps[within])) if within.any() else float("nan")
    g_off, _, xy = resample_tracks(off, tracks.time, np.stack([tracks.x, tracks.y], axis=1), dt)
    tr = np.repeat(np.arange(n), np.diff(g_off))
    step = np.hypot(np.diff(xy[:, 0]), np.diff(xy[:, 1])) if len(xy) > 1 else np.empty(0)
    ok1 = tr[1:] == tr[:-1]
    speed = step[ok1] / dt
    length = np.bincount(tr[1:][ok1], weights=step[ok1], minlength=n) if n else np.empty(0)
    # samples k, k+1, k+2 (acceleration) or k..k+3 (jerk) all of one track
    v_all = step / dt
    acc_all = np.diff(v_all) / dt
    ok2 = tr[2:] == tr[:-2]
    jerk_all = np.diff(acc_all) / dt
    ok3 = tr[3:] == tr[:-3]
    vt = tracks.vtype.astype(np.int8)
    return Kinematics(
        dt=dt, speed=speed, speed_type=vt[tr[1:][ok1]],
        acc=acc_all[ok2], acc_type=vt[tr[2:][ok2]],
        jerk=jerk_all[ok3], jerk_type=vt[tr[3:][ok3]],
        track_type=vt, duration=duration, length=length,
        n_points=len(tracks.time), frame_dt=[frame_dt], files=[tracks.source])


def merge(parts: list[Kinematics]) -> Kinematics:
    """Concatenate the samples of several files (same ``dt``)."""
    if not parts:
        raise ValueError("merge: nothing to merge")
    cat = {name: np.concatenate([getattr(p, name) for p in parts])
           for name in ("speed", "speed_type", "acc", "acc_type", "jerk", "jerk_type",
                        "track_type", "duration", "length")}
    return Kinematics(dt=parts[0].dt, **cat, n_points=sum(p.n_points for p in parts),
                      frame_dt=[d for p in parts for d in p.frame_dt],
                      files=[f for p in parts for f in p.files])


def load_kinematics(path: str | Path, dt: float = 0.4, strict: bool = True) -> Kinematics:
    """Kinematics of every file ``path`` stands for (see :func:`csv_files`), file by file
    so that only the ``dt``-grid samples of a large folder stay in memory."""
    if not dt > 0:
        raise ValueError(f"--dt must be positive (got {dt})")
    parts = []
    for f in csv_files(path):
        fmt = file_format(f)
        tracks = read_raw(f, strict=strict) if fmt == "raw" else read_long(f)
        parts.append(kinematics(tracks, dt))
    return merge(parts)


# --------------------------------------------------------------------------- summary

METRICS: tuple[tuple[str, str, str], ...] = (
    # key, label, format
    ("files", "files", "{:.0f}"),
    ("tracks", "tracks", "{:.0f}"),
    ("frames", "recorded frames", "{:.0f}"),
    ("frame_dt_s", "frame spacing (s)", "{:.3g}"),
    ("hours", "vehicle-hours", "{:.2f}"),
    ("duration_p50_s", "track duration p50 (s)", "{:.1f}"),
    ("duration_mean_s", "track duration mean (s)", "{:.1f}"),
    ("length_p50_m", "track length p50 (m)", "{:.1f}"),
    ("length_mean_m", "track length mean (m)", "{:.1f}"),
    ("speed_p10", "speed p10 (m/s)", "{:.2f}"),
    ("speed_p50", "speed p50 (m/s)", "{:.2f}"),
    ("speed_p90", "speed p90 (m/s)", "{:.2f}"),
    ("speed_mean", "speed mean (m/s)", "{:.2f}"),
    ("stopped_share", "stopped share", "{:.3f}"),
    ("accel_std", "accel. std (m/s2)", "{:.2f}"),
    ("accel_abs_p90", "|accel.| p90 (m/s2)", "{:.2f}"),
    ("jerk_std", "jerk std (m/s3)", "{:.2f}"),
    ("jerk_abs_p50", "|jerk| p50 (m/s3)", "{:.2f}"),
    ("jerk_abs_p90", "|jerk| p90 (m/s3)", "{:.2f}"),
)
"""Rows of the overall table."""

TYPE_METRICS: tuple[str, ...] = ("tracks", "duration_p50_s", "speed_p50", "speed_p90",
                                 "stopped_share", "accel_std", "jerk_abs_p90")
"""Rows of each per-type block."""


def _q(a: np.ndarray, q: float) -> float:
    return float(np.quantile(a, q)) if len(a) else float("nan")


def _std(a: np.ndarray) -> float:
    return float(np.std(a)) if len(a) else float("nan")


def summarize(kin: Kinematics, stop_speed: float = 0.5, vtype: int | None = None) -> dict:
    """The metrics of :data:`METRICS` for all tracks or those of one type code."""
    def sel(values: np.ndarray, types: np.ndarray) -> np.ndarray:
        return values if vtype is None else values[types == vtype]

    v = sel(kin.speed, kin.speed_type)
    a = sel(kin.acc, kin.acc_type)
    j = sel(kin.jerk, kin.jerk_type)
    dur = sel(kin.duration, kin.track_type)
    ln = sel(kin.length, kin.track_type)
    fdt = [d for d in kin.frame_dt if np.isfinite(d)]
    return {
        "files": len(kin.files),
        "tracks": int(len(dur)),
        "frames": kin.n_points if vtype is None else None,
        "frame_dt_s": float(np.median(fdt)) if fdt else float("nan"),
        "hours": float(dur.sum() / 3600.0),
        "duration_p50_s": _q(dur, 0.5), "duration_mean_s": float(dur.mean()) if len(dur)
        else float("nan"),
        "length_p50_m": _q(ln, 0.5), "length_mean_m": float(ln.mean()) if len(ln)
        else float("nan"),
        "speed_p10": _q(v, 0.1), "speed_p50": _q(v, 0.5), "speed_p90": _q(v, 0.9),
        "speed_mean": float(v.mean()) if len(v) else float("nan"),
        "stopped_share": float((v < stop_speed).mean()) if len(v) else float("nan"),
        "accel_std": _std(a), "accel_abs_p90": _q(np.abs(a), 0.9),
        "jerk_std": _std(j), "jerk_abs_p50": _q(np.abs(j), 0.5),
        "jerk_abs_p90": _q(np.abs(j), 0.9),
    }


def realism(kin: Kinematics, stop_speed: float = 0.5) -> dict:
    """``{"overall": summary, "by_type": {type name: summary}, "dt_s", "stop_speed_ms"}``."""
    codes = sorted(int(c) for c in np.unique(kin.track_type))
    return {
        "dt_s": kin.dt, "stop_speed_ms": stop_speed, "files_read": kin.files,
        "overall": summarize(kin, stop_speed),
        "by_type": {type_name(c): summarize(kin, stop_speed, c) for c in codes},
    }


def _cell(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return fmt.format(value)


def format_table(results: dict[str, dict]) -> str:
    """Side-by-side text table of :func:`realism` results keyed by column label."""
    labels = list(results)
    fmts = {k: f for k, _, f in METRICS}
    names = {k: n for k, n, _ in METRICS}
    width = max(12, *(len(s) for s in labels))
    lw = 30
    first = next(iter(results.values()))
    head = (f"realism (speeds from positions at {first['dt_s']:g} s, stopped = below "
            f"{first['stop_speed_ms']:g} m/s)")
    rows = [head, " " * lw + "".join(s.rjust(width + 2) for s in labels)]
    for key, name, fmt in METRICS:
        rows.append(name.ljust(lw) + "".join(
            _cell(results[s]["overall"][key], fmt).rjust(width + 2) for s in labels))
    types = [type_name(c) for c in (*range(len(VEHICLE_TYPES)), UNKNOWN_TYPE)]
    for t in types:
        if not any(t in results[s]["by_type"] for s in labels):
            continue
        rows.append(f"-- {t}")
        for key in TYPE_METRICS:
            rows.append(("  " + names[key]).ljust(lw) + "".join(
                _cell(results[s]["by_type"].get(t, {}).get(key), fmts[key]).rjust(width + 2)
                for s in labels))
    return "\n".join(rows)


def _label(path: Path, taken: set[str]) -> str:
    p = path.resolve()
    label = p.name if p.name != "raw" else f"{p.parent.name}/raw"
    if label in taken:
        label = str(path)
    return label


# --------------------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("raw_dir", type=Path, metavar="RAW_DIR",
                        help="folder of raw pNEUMA (or long-format) CSVs, one such file, or "
                             "a `lasil-pyg synth` output folder (its raw/ is read)")
    parser.add_argument("--against", type=Path, default=None, metavar="OTHER_DIR",
                        help="second folder or file, printed side by side")
    parser.add_argument("--dt", type=V.float_in(0.0, 60.0, lo_open=True), default=0.4,
                        help="grid spacing of the finite differences in s (default 0.4)")
    parser.add_argument("--stop-speed", type=V.non_negative_float, default=0.5,
                        help="speed below which a sample counts as stopped, m/s (default 0.5)")
    parser.add_argument("--lenient", action="store_true",
                        help="skip malformed lines of raw files instead of failing")
    parser.add_argument("--json", type=Path, default=None, dest="json_out", metavar="OUT",
                        help="also write the numbers as JSON")


def run(args: argparse.Namespace) -> int:
    """Print the table (and write ``--json``); bad input raises ``FileNotFoundError`` or
    ``ValueError`` naming the file, line and field (the CLI prints it as one line)."""
    paths = [args.raw_dir] + ([args.against] if args.against is not None else [])
    results: dict[str, dict] = {}
    for p in paths:
        kin = load_kinematics(p, dt=float(args.dt), strict=not args.lenient)
        results[_label(p, set(results))] = realism(kin, float(args.stop_speed))
    print(format_table(results))
    if args.json_out is not None:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(results, indent=1) + "\n")
        print(f"wrote {args.json_out}")
    return 0
