"""The raw pNEUMA format: reader, writer, resampling, file names.

A raw pNEUMA file holds one recording (date, drone, period), e.g.
``20181024_d1_0830_0900.csv``. Fields are separated by ``"; "``; the first line names ten
columns::

    track_id; type; traveled_d; avg_speed; lat; lon; speed; lon_acc; lat_acc; time

and every following line is one vehicle: 4 fixed fields (track id, type, distance travelled
in m, average speed in km/h) followed by one group of 6 fields per frame (lat, lon in WGS84
degrees, speed in km/h, longitudinal and lateral acceleration in m/s^2, time in s since the
file's start). Lines may end with a trailing separator.

Reading rules (:func:`read_pneuma_csv`):

- Types are normalised to :data:`lasil_pyg.features.VEHICLE_TYPES` codes (``Car``, ``Taxi``,
  ``Motorcycle``, ``Bus``, ``Medium Vehicle``, ``Heavy Vehicle``; case and inner blanks are
  ignored, so ``MediumVehicle`` / ``medium_vehicle`` also work).
- Rows of non-motorised road users (types ``Pedestrian``, ``Bicycle``, also ``Bike``,
  ``Cyclist``, ``Person``) are not vehicles for LASIL: they are skipped *in both modes* and
  counted in ``PneumaTracks.skipped`` under ``"pedestrian"`` / ``"bicycle"``.
- Anything malformed raises ``ValueError("FILE:LINE: field F: ...")`` (1-based line):
  wrong header, wrong field count (a group of 6 cut short, no frame at all), non-numeric
  field, NaN/inf, time not strictly increasing within a track, unknown type, duplicated
  track id. With ``strict=False`` such a line is skipped instead, counted in
  ``skipped[reason]`` and its message kept in ``errors``; a wrong header always raises.
  Blank lines carry no data and are ignored.
- Numbers are parsed exactly (correctly rounded to float64, no truncation of times).

Writing (:func:`write_pneuma_csv`) uses the decimals of real pNEUMA files by default
(:data:`DEFAULT_DECIMALS`: lat/lon 6, speed and accelerations 4, time 2, traveled_d 2,
avg_speed 6); ``decimals=None`` writes the shortest exact representation instead. A file
written with given decimals reads back to values that write to the same text, so
``read(write(read(f))) == read(f)`` exactly.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lasil_pyg.features import PNEUMA_TYPE_NAMES, VEHICLE_TYPES

HEADER: tuple[str, ...] = (
    "track_id", "type", "traveled_d", "avg_speed",
    "lat", "lon", "speed", "lon_acc", "lat_acc", "time",
)
"""Column names of the first line of a raw file."""

POINT_FIELDS: tuple[str, ...] = HEADER[4:]
"""The 6 fields of one frame group."""

DEFAULT_DECIMALS: dict[str, int] = {
    "traveled_d": 2, "avg_speed": 6,
    "lat": 6, "lon": 6, "speed": 4, "lon_acc": 4, "lat_acc": 4, "time": 2,
}
"""Decimals written per field (those of the real pNEUMA files)."""

NON_VEHICLE_TYPES: dict[str, str] = {
    "pedestrian": "pedestrian", "person": "pedestrian",
    "bicycle": "bicycle", "bike": "bicycle", "cyclist": "bicycle",
}
"""Normalised type name -> ``skipped`` key of rows that are skipped (not vehicles)."""


def _norm_type(name: str) -> str:
    return re.sub(r"[\s_\-]+", "", name).lower()


_TYPE_CODES: dict[str, int] = {}
for _i, (_a, _b) in enumerate(zip(VEHICLE_TYPES, PNEUMA_TYPE_NAMES)):
    _TYPE_CODES[_norm_type(_a)] = _i
    _TYPE_CODES[_norm_type(_b)] = _i


def vehicle_type_code(name: str) -> int:
    """Type name (pNEUMA, SUMO or normalised spelling) -> index into ``VEHICLE_TYPES``.

    Raises ``KeyError`` for an unknown type.
    """
    return _TYPE_CODES[_norm_type(name)]


@dataclass
class PneumaTracks:
    """All tracks of one raw file as flat arrays (``V`` tracks, ``P`` points).

    Per track: ``track_id`` [V] int64, ``vtype`` [V] int8 (index into ``VEHICLE_TYPES``),
    ``traveled_d`` [V] f64 (m), ``avg_speed`` [V] f64 (km/h), ``offsets`` [V+1] int64 (points
    of track ``i`` are ``offsets[i]:offsets[i+1]``). Per point, float64: ``lat``, ``lon``
    (degrees), ``speed`` (km/h), ``lon_acc``, ``lat_acc`` (m/s^2), ``time`` (s since the file
    start). ``skipped``: reason -> number of lines skipped; ``errors``: ``"file:line: message"``
    of every line skipped for being malformed (non-strict reading); ``source``: file read.
    """

    track_id: np.ndarray
    vtype: np.ndarray
    traveled_d: np.ndarray
    avg_speed: np.ndarray
    offsets: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    speed: np.ndarray
    lon_acc: np.ndarray
    lat_acc: np.ndarray
    time: np.ndarray
    skipped: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    source: str = ""

    def __post_init__(self) -> None:
        self.track_id = np.asarray(self.track_id, dtype=np.int64)
        self.vtype = np.asarray(self.vtype, dtype=np.int8)
        self.traveled_d = np.asarray(self.traveled_d, dtype=np.float64)
        self.avg_speed = np.asarray(self.avg_speed, dtype=np.float64)
        self.offsets = np.asarray(self.offsets, dtype=np.int64)
        for name in POINT_FIELDS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        v, p = len(self.track_id), len(self.time)
        if len(self.offsets) != v + 1 or self.offsets[0] != 0 or self.offsets[-1] != p:
            raise ValueError(f"PneumaTracks: offsets must have {v + 1} entries from 0 to {p}")
        for name in ("vtype", "traveled_d", "avg_speed"):
            if len(getattr(self, name)) != v:
                raise ValueError(f"PneumaTracks: {name} must have {v} entries")
        for name in POINT_FIELDS:
            if len(getattr(self, name)) != p:
                raise ValueError(f"PneumaTracks: {name} must have {p} entries")

    def __len__(self) -> int:
        return len(self.track_id)

    @property
    def n_points(self) -> int:
        return len(self.time)

    @property
    def lengths(self) -> np.ndarray:
        """[V] number of points of each track."""
        return np.diff(self.offsets)

    def track(self, i: int) -> dict[str, np.ndarray | int | float | str]:
        """Track ``i`` as a dict: scalar fields and its point arrays (views)."""
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        out: dict = {
            "track_id": int(self.track_id[i]),
            "vtype": int(self.vtype[i]),
            "type": VEHICLE_TYPES[int(self.vtype[i])],
            "traveled_d": float(self.traveled_d[i]),
            "avg_speed": float(self.avg_speed[i]),
        }
        for name in POINT_FIELDS:
            out[name] = getattr(self, name)[a:b]
        return out

    def select(self, mask: np.ndarray) -> PneumaTracks:
        """Tracks where ``mask`` ([V] bool, or an index array) holds, in order."""
        idx = np.arange(len(self))[np.asarray(mask)]
        lens = self.lengths[idx]
        offsets = np.zeros(len(idx) + 1, dtype=np.int64)
        np.cumsum(lens, out=offsets[1:])
        # Point gather without a per-track loop: start of each track repeated + rank inside.
        starts = np.repeat(self.offsets[idx], lens)
        rank = np.arange(offsets[-1]) - np.repeat(offsets[:-1], lens)
        pidx = starts + rank
        return PneumaTracks(
            track_id=self.track_id[idx], vtype=self.vtype[idx],
            traveled_d=self.traveled_d[idx], avg_speed=self.avg_speed[idx], offsets=offsets,
            **{name: getattr(self, name)[pidx] for name in POINT_FIELDS},
            skipped=dict(self.skipped), errors=list(self.errors), source=self.source,
        )

    def equals(self, other: PneumaTracks) -> bool:
        """Exact equality of every array (not of ``skipped``/``errors``/``source``)."""
        names = ("track_id", "vtype", "traveled_d", "avg_speed", "offsets", *POINT_FIELDS)
        return all(np.array_equal(getattr(self, n), getattr(other, n)) for n in names)


class _LineError(Exception):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _fail_field(tail: str, n_fixed: int) -> tuple[int, str, str]:
    """Slow path after a fast parse failed: (0-based field index, column name, text)."""
    for j, text in enumerate(tail.split(";")):
        t = text.strip()
        try:
            float(t)
        except ValueError:
            k = n_fixed + j
            return k, _column_name(k), t
    return -1, "", ""


def _column_name(k: int) -> str:
    if k < 4:
        return HEADER[k]
    g, c = divmod(k - 4, 6)
    return f"{POINT_FIELDS[c]} (frame {g + 1})"


def _parse_numbers(tail: str) -> np.ndarray | None:
    """';'-separated numbers -> [n] float64, or None when some field is not a number.

    Fast path (canonical ``"; "`` separators): one C-level ``np.fromstring`` over the line
    with the blanks removed. ``np.fromstring`` silently turns a blank field into -1, so the
    fast path is only taken when every blank follows a separator and no field is empty;
    any other spacing goes through ``float()`` per field (exact too, just slower).
    """
    if tail.count(" ") == tail.count("; ") and "\t" not in tail:
        compact = tail.replace(" ", "")
        if compact.startswith(";") or ";;" in compact:
            return None
        try:
            return np.fromstring(compact, sep=";")
        except ValueError:
            return None
    try:
        return np.array([float(f) for f in tail.split(";")], dtype=np.float64)
    except ValueError:
        return None


def _parse_line(line: str) -> tuple[int, str, float, float, np.ndarray]:
    """One data line -> (track id, type text, traveled_d, avg_speed, [F, 6] frames)."""
    parts = line.split(";", 4)
    if len(parts) < 5:
        raise _LineError("field_count",
                         f"{len(parts)} fields, expected 4 fixed fields and groups of 6")
    tid_s, type_s, dist_s, avg_s, tail = parts
    try:
        tid = int(tid_s.strip())
    except ValueError:
        raise _LineError("non_numeric",
                         f"field 1 (track_id): not an integer: {tid_s.strip()!r}") from None
    fixed = []
    for k, s in ((2, dist_s), (3, avg_s)):
        try:
            val = float(s.strip())
        except ValueError:
            raise _LineError("non_numeric",
                             f"field {k + 1} ({HEADER[k]}): not a number: {s.strip()!r}") from None
        if not math.isfinite(val):
            raise _LineError("non_finite", f"field {k + 1} ({HEADER[k]}): {s.strip()!r}")
        fixed.append(val)
    # Trailing separator (and blanks) allowed; np.fromstring must not see a trailing ';'.
    tail = tail.strip()
    if tail.endswith(";"):
        tail = tail[:-1].rstrip()
    n_fields = tail.count(";") + 1 if tail.strip() else 0
    vals = _parse_numbers(tail) if n_fields else np.empty(0)
    if vals is None or len(vals) != n_fields:
        k, name, text = _fail_field(tail, 4)
        if k < 0:
            raise _LineError("non_numeric", "unparsable numeric fields")
        what = "empty field" if text == "" else f"not a number: {text!r}"
        raise _LineError("non_numeric", f"field {k + 1} ({name}): {what}")
    if n_fields == 0 or n_fields % 6:
        raise _LineError(
            "field_count",
            f"{4 + n_fields} fields: {n_fields} frame fields is not a positive multiple of 6"
            + (f" (last group cut short after {n_fields % 6} fields)" if n_fields % 6 else ""))
    bad = ~np.isfinite(vals)
    if bad.any():
        k = int(np.argmax(bad)) + 4
        raise _LineError("non_finite", f"field {k + 1} ({_column_name(k)}): {vals[k - 4]!r}")
    frames = vals.reshape(-1, 6)
    t = frames[:, 5]
    if len(t) > 1:
        back = np.diff(t) <= 0
        if back.any():
            g = int(np.argmax(back)) + 1
            k = 4 + 6 * g + 5
            raise _LineError(
                "time_not_increasing",
                f"field {k + 1} ({_column_name(k)}): time {t[g]!r} not after {t[g - 1]!r}")
    return tid, type_s.strip(), fixed[0], fixed[1], frames


def _check_header(line: str, where: str) -> None:
    cols = [c.strip() for c in line.split(";")]
    if cols and cols[-1] == "":
        cols = cols[:-1]
    if len(cols) > 0:
        cols[0] = cols[0].lstrip("\ufeff")
    if tuple(cols) != HEADER:
        for k, (got, want) in enumerate(zip(cols, HEADER)):
            if got != want:
                raise ValueError(f"{where}:1: field {k + 1}: header {got!r}, expected {want!r}"
                                 f" (a raw pNEUMA header is '{'; '.join(HEADER)}')")
        raise ValueError(f"{where}:1: header has {len(cols)} columns, expected {len(HEADER)}: "
                         f"'{'; '.join(HEADER)}'")


def read_pneuma_csv(path: str | Path, strict: bool = True) -> PneumaTracks:
    """Read one raw pNEUMA file (see the module docstring for the rules).

    Args:
        path: the raw CSV file.
        strict: raise on the first malformed line (default); else skip it and record it.

    Returns:
        the file's :class:`PneumaTracks` (tracks in file order).
    """
    path = Path(path)
    where = str(path)
    with open(path, encoding="utf-8", newline="") as fh:
        text = fh.read()
    lines = text.splitlines()
    if not lines:
        raise ValueError(f"{where}:1: empty file (expected the header line)")
    _check_header(lines[0], where)
    skipped: dict[str, int] = {}
    errors: list[str] = []
    tids: list[int] = []
    codes: list[int] = []
    dists: list[float] = []
    avgs: list[float] = []
    chunks: list[np.ndarray] = []
    seen: dict[int, int] = {}
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            tid, type_s, dist, avg, frames = _parse_line(line)
            key = _norm_type(type_s)
            if key in NON_VEHICLE_TYPES:
                reason = NON_VEHICLE_TYPES[key]
                skipped[reason] = skipped.get(reason, 0) + 1
                continue
            if key not in _TYPE_CODES:
                raise _LineError("unknown_type", f"field 2 (type): unknown vehicle type "
                                 f"{type_s!r} (known: {', '.join(PNEUMA_TYPE_NAMES)})")
            if tid in seen:
                raise _LineError("duplicate_track_id", f"field 1 (track_id): track id {tid} "
                                 f"already used on line {seen[tid]}")
        except _LineError as err:
            msg = f"{where}:{lineno}: {err}"
            if strict:
                raise ValueError(msg) from None
            skipped[err.reason] = skipped.get(err.reason, 0) + 1
            errors.append(msg)
            continue
        seen[tid] = lineno
        tids.append(tid)
        codes.append(_TYPE_CODES[key])
        dists.append(dist)
        avgs.append(avg)
        chunks.append(frames)
    lens = np.array([len(c) for c in chunks], dtype=np.int64)
    offsets = np.zeros(len(chunks) + 1, dtype=np.int64)
    np.cumsum(lens, out=offsets[1:])
    pts = np.concatenate(chunks) if chunks else np.empty((0, 6))
    return PneumaTracks(
        track_id=np.array(tids, dtype=np.int64), vtype=np.array(codes, dtype=np.int8),
        traveled_d=np.array(dists), avg_speed=np.array(avgs), offsets=offsets,
        **{name: np.ascontiguousarray(pts[:, c]) for c, name in enumerate(POINT_FIELDS)},
        skipped=skipped, errors=errors, source=where,
    )


def write_pneuma_csv(path: str | Path, tracks: PneumaTracks,
                     decimals: dict[str, int] | None = DEFAULT_DECIMALS) -> Path:
    """Write ``tracks`` in the raw pNEUMA format (header, ``"; "`` separators, trailing ``"; "``).

    Args:
        path: output file.
        tracks: the tracks (types written with their pNEUMA spelling).
        decimals: decimals per field (missing fields: the defaults); ``None`` writes the
            shortest representation that reads back to the same float64 (``repr``).
    """
    path = Path(path)
    if decimals is None:
        fmt = {name: "%r" for name in HEADER[2:]}
    else:
        d = {**DEFAULT_DECIMALS, **decimals}
        fmt = {name: f"%.{int(d[name])}f" for name in HEADER[2:]}
    group = "; ".join(fmt[n] for n in POINT_FIELDS) + "; "
    pts = np.stack([getattr(tracks, n) for n in POINT_FIELDS], axis=1)
    if decimals is None:
        pts = pts.tolist()  # python floats: %r of a float is its shortest exact repr
    head_fmt = "%d; %s; " + fmt["traveled_d"] + "; " + fmt["avg_speed"] + "; "
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("; ".join(HEADER) + "\n")
        for i in range(len(tracks)):
            a, b = int(tracks.offsets[i]), int(tracks.offsets[i + 1])
            head = head_fmt % (int(tracks.track_id[i]), PNEUMA_TYPE_NAMES[int(tracks.vtype[i])],
                               float(tracks.traveled_d[i]), float(tracks.avg_speed[i]))
            flat = tuple(np.asarray(pts[a:b]).ravel().tolist())
            fh.write(head + (group * (b - a)) % flat + "\n")
    return path


# --------------------------------------------------------------------------- resampling

_GRID_EPS = 1e-9  # relative slack so that times like 3*0.4 = 1.2000000000000002 hit the grid


def _grid_range(t0: np.ndarray, t1: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """First and last grid index k with k*dt inside [t0, t1] (element-wise)."""
    k0 = np.ceil(np.asarray(t0) / dt - _GRID_EPS).astype(np.int64)
    k1 = np.floor(np.asarray(t1) / dt + _GRID_EPS).astype(np.int64)
    return k0, k1


def resample_track(time: np.ndarray, x: np.ndarray, y: np.ndarray,
                   dt: float = 0.4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear interpolation of one track onto the global grid ``t = k * dt``.

    Args:
        time: [T] strictly increasing times (s).
        x, y: [T] positions (or any values).
        dt: grid spacing (s).

    Returns:
        ``(steps [K] int64, x [K], y [K])`` for every grid time inside ``[time[0], time[-1]]``
        (K may be 0 for a track shorter than ``dt`` that contains no grid time).
    """
    time = np.asarray(time, dtype=np.float64)
    if len(time) == 0:
        return np.empty(0, np.int64), np.empty(0), np.empty(0)
    k0, k1 = _grid_range(time[0], time[-1], dt)
    steps = np.arange(int(k0), int(k1) + 1, dtype=np.int64)
    tg = np.clip(steps * dt, time[0], time[-1])
    return steps, np.interp(tg, time, x), np.interp(tg, time, y)


def resample_tracks(offsets: np.ndarray, time: np.ndarray, values: np.ndarray,
                    dt: float = 0.4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All tracks at once: linear interpolation onto the grid ``t = k * dt``.

    Args:
        offsets: [V+1] track offsets into the point arrays.
        time: [P] times, strictly increasing within each track.
        values: [P] or [P, D] values to interpolate.
        dt: grid spacing (s).

    Returns:
        ``(out_offsets [V+1], steps [K] int64, values [K] or [K, D])``: the grid points of
        track ``v`` are ``out_offsets[v]:out_offsets[v+1]``.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    time = np.asarray(time, dtype=np.float64)
    vals = np.asarray(values, dtype=np.float64)
    squeeze = vals.ndim == 1
    if squeeze:
        vals = vals[:, None]
    n = len(offsets) - 1
    lens = np.diff(offsets)
    out_off = np.zeros(n + 1, dtype=np.int64)
    if n == 0 or len(time) == 0:
        empty = np.empty((0, vals.shape[1]))
        return out_off, np.empty(0, np.int64), empty[:, 0] if squeeze else empty
    has = lens > 0
    t0 = np.where(has, time[np.minimum(offsets[:-1], len(time) - 1)], 0.0)
    t1 = np.where(has, time[np.maximum(offsets[1:] - 1, 0)], -1.0)
    k0, k1 = _grid_range(t0, t1, dt)
    cnt = np.where(has, np.maximum(k1 - k0 + 1, 0), 0)
    np.cumsum(cnt, out=out_off[1:])
    track = np.repeat(np.arange(n), cnt)
    steps = np.repeat(k0, cnt) + (np.arange(out_off[-1]) - np.repeat(out_off[:-1], cnt))
    tg = np.clip(steps * dt, t0[track], t1[track])
    # Segment search per point without a per-track loop: search within each track's own
    # slice by offsetting both sides by a per-track key larger than any time span.
    span = float(np.max(t1[has] - t0[has])) + 1.0 + 2.0 * dt
    key_pts = np.repeat(np.arange(n) * span, lens) + (time - np.repeat(t0, lens))
    key_grid = track * span + (tg - t0[track])
    j = np.searchsorted(key_pts, key_grid, side="right") - 1
    j = np.clip(j, offsets[track], np.maximum(offsets[track + 1] - 2, offsets[track]))
    j1 = np.minimum(j + 1, offsets[track + 1] - 1)
    ta, tb = time[j], time[j1]
    w = np.where(tb > ta, (tg - ta) / np.where(tb > ta, tb - ta, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]
    out = vals[j] * (1.0 - w) + vals[j1] * w
    return out_off, steps, out[:, 0] if squeeze else out


def tracks_to_xy(tracks: PneumaTracks, geo) -> tuple[np.ndarray, np.ndarray]:
    """[P] network x, y (m) of every point, through ``geo.lonlat_to_xy(lon, lat)``."""
    x, y = geo.lonlat_to_xy(tracks.lon, tracks.lat)
    return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)


# --------------------------------------------------------------------------- file names

class PneumaFileName(NamedTuple):
    """Parts of a raw file name ``<date>_d<drone>_<start>_<end>.csv``."""

    date: str   # YYYYMMDD
    drone: int  # drone number
    start: str  # HHMM
    end: str    # HHMM


_NAME_RE = re.compile(r"^(\d{8})_d(\d+)_(\d{4})_(\d{4})(?:\.csv)?$")


def parse_pneuma_filename(name: str | Path) -> PneumaFileName:
    """``20181024_d1_0830_0900.csv`` -> ``PneumaFileName('20181024', 1, '0830', '0900')``."""
    import datetime as _dt

    base = Path(name).name
    m = _NAME_RE.match(base)
    if m is None:
        raise ValueError(f"{name}: not a pNEUMA file name (expected "
                         "<YYYYMMDD>_d<drone>_<HHMM>_<HHMM>.csv, e.g. 20181024_d1_0830_0900.csv)")
    date, drone, start, end = m.group(1), int(m.group(2)), m.group(3), m.group(4)
    try:
        _dt.datetime.strptime(date, "%Y%m%d")
        ts = _dt.datetime.strptime(start, "%H%M")
        te = _dt.datetime.strptime(end, "%H%M")
    except ValueError as err:
        raise ValueError(f"{name}: invalid date or time in pNEUMA file name ({err})") from None
    if te <= ts:
        raise ValueError(f"{name}: period end {end} is not after its start {start}")
    return PneumaFileName(date, drone, start, end)


def pneuma_filename(date: str, drone: int, start: str, end: str) -> str:
    """Inverse of :func:`parse_pneuma_filename` (validated)."""
    name = f"{date}_d{int(drone)}_{start}_{end}.csv"
    parse_pneuma_filename(name)
    return name
