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

- Types are normalised to :data:`lasil_pyg.constants.VEHICLE_TYPES` codes (``Car``, ``Taxi``,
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
- Values must lie in the ranges the format implies (reasons ``<field>_range``, same
  strict/non-strict handling and ``FILE:LINE: field F (name): ...`` messages): lat in
  -90..90, lon in -180..180, speed and avg_speed in 0..:data:`MAX_SPEED_KMH` (200 km/h),
  traveled_d >= 0, track id in 0..2**63-1 (int64); times >= 0 and at most the period the
  file name gives plus :data:`PERIOD_SLACK_S` (``20181024_d1_0830_0900.csv``: 1800 + 2 s),
  or :data:`MAX_TIME_S` (a day) for a file not named like a recording. Accelerations must
  only be finite. ``check_ranges=False`` turns this off (track ids must fit int64 anyway).
- A time step of more than ``max_gap`` (:data:`MAX_GAP_S`, 1 s) inside a line means the
  vehicle was not tracked in between: the track is split there (:func:`split_time_gaps`),
  so resampling never interpolates across the gap. The first piece keeps the track id, later
  pieces get ``max(track ids of the file) + 1, + 2, ...`` in file order; ``raw_id`` keeps the
  line's id and ``gap_splits`` counts the splits.
- Bytes that are not UTF-8 raise ``FILE:LINE: not UTF-8 text: byte 0x.. at character C``
  (reason ``not_utf8`` when not strict; on the first line, always raised).
- Numbers are parsed exactly (correctly rounded to float64, no truncation of times).

Speed: a plain-ASCII file is read through a memory map. Where the optional C extension
``lasil_pyg.data._pneuma_kernel`` is built (``setup.py``; see :func:`reader_kernel`), it
decodes the frame fields of every line of plain numbers, correctly rounded; otherwise
vectorised numpy decoders do: a dot-anchored one for the canonical layout of real files
(``"; "`` separators, frame fields with at most 4 integer digits and 6 decimals). Other
plain decimals go through a general fixed-point numpy decoder; lines none takes, and files
with other characters, go through an exact per-line parser, which also names every error.
All give the same float64 bits and the same errors (see the comments above
:func:`_canon_batch` and in ``_pneuma_kernel.c``; ``benchmarks/bench_pneuma_parse.py``
measures the speed; ``LASIL_PYG_PURE_READER=1`` or ``kernel=False`` turns the kernel off).
Each line's columns are stored and checked (times, ranges, gaps) while they are still in
cache, so no pass over the whole output follows when nothing is wrong.

Writing (:func:`write_pneuma_csv`) uses the decimals of real pNEUMA files by default
(:data:`DEFAULT_DECIMALS`: lat/lon 6, speed and accelerations 4, time 2, traveled_d 2,
avg_speed 6); ``decimals=None`` writes the shortest exact representation instead. A file
written with given decimals reads back to values that write to the same text, so
``read(write(read(f))) == read(f)`` exactly.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lasil_pyg.constants import PNEUMA_TYPE_NAMES, VEHICLE_TYPES

try:  # the optional compiled first tier of the reader (setup.py builds it where it can)
    from lasil_pyg.data import _pneuma_kernel as _KERNEL
except ImportError:  # not built (no C compiler at install time): the numpy decoders
    _KERNEL = None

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
    ``raw_id`` [V] int64: the track id on the raw line each track comes from (equal to
    ``track_id`` except for the later pieces of a track split at a time gap, see
    :func:`split_time_gaps`; default ``track_id``); ``gap_splits``: number of such splits.
    ``raw_id``, ``gap_splits``, ``skipped``, ``errors`` and ``source`` are provenance, not
    compared by :meth:`equals`.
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
    raw_id: np.ndarray | None = None
    gap_splits: int = 0

    def __post_init__(self) -> None:
        self.track_id = np.asarray(self.track_id, dtype=np.int64)
        self.raw_id = self.track_id.copy() if self.raw_id is None else \
            np.asarray(self.raw_id, dtype=np.int64)
        self.vtype = np.asarray(self.vtype, dtype=np.int8)
        self.traveled_d = np.asarray(self.traveled_d, dtype=np.float64)
        self.avg_speed = np.asarray(self.avg_speed, dtype=np.float64)
        self.offsets = np.asarray(self.offsets, dtype=np.int64)
        for name in POINT_FIELDS:
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        v, p = len(self.track_id), len(self.time)
        if len(self.offsets) != v + 1 or self.offsets[0] != 0 or self.offsets[-1] != p:
            raise ValueError(f"PneumaTracks: offsets must have {v + 1} entries from 0 to {p}")
        for name in ("vtype", "traveled_d", "avg_speed", "raw_id"):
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
            raw_id=self.raw_id[idx], gap_splits=self.gap_splits,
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
    tid, dist, avg = _parse_fixed(tid_s, dist_s, avg_s)
    frames = _parse_tail(tail)
    return tid, type_s.strip(), dist, avg, frames


def _parse_fixed(tid_s: str, dist_s: str, avg_s: str) -> tuple[int, float, float]:
    """Fixed fields 1, 3, 4 -> (track id, traveled_d, avg_speed); raises ``_LineError``."""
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
    return tid, fixed[0], fixed[1]


def _parse_tail(tail: str) -> np.ndarray:
    """Frame fields (everything after field 4) -> [F, 6] frames; raises ``_LineError``."""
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
    return frames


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


# ------------------------------------------------------------------- value ranges
#
# What the format implies about the values of a line that parsed (checked in both modes,
# after the syntax): frame fields lat in -90..90, lon in -180..180 (WGS84 degrees), speed in
# 0..MAX_SPEED_KMH; time >= 0 and at most the recording period the file name gives (plus
# PERIOD_SLACK_S), or MAX_TIME_S for a file not named like a recording; accelerations only
# finite. Fixed fields: track id in 0..MAX_TRACK_ID (it must fit the int64 column),
# traveled_d >= 0, avg_speed in 0..MAX_SPEED_KMH. The columns of each canonical line are
# checked with min/max reductions as they are stored, while in cache (the common case:
# nothing out of range); a line flagged so is named by the exact per-line check
# (:meth:`_Limits.line_error`), the same predicate that checks lines decoded by the other
# tiers.

MAX_SPEED_KMH = 200.0
"""Highest plausible speed (km/h) of a frame (``speed``) or a track (``avg_speed``)."""

MAX_TRACK_ID = 2**63 - 1
"""Largest track id (ids are non-negative and must fit int64)."""

PERIOD_SLACK_S = 2.0
"""Times may exceed the period of the file name (e.g. 1800 s for ``..._0830_0900``) by this."""

MAX_TIME_S = 86400.0
"""Upper bound of times in a file not named like a recording (no recording is a day long)."""

MAX_GAP_S = 1.0
"""A time step above this between consecutive frames of a line splits the track there."""

_GAP_EPS = 1e-6  # s: a step of exactly max_gap in decimals (e.g. 12.34 - 11.34) is no gap

_RANGE_ROWS = (0, 1, 2, 5)  # lat, lon, speed, time (accelerations: finite only)


def period_seconds(path: str | Path) -> float | None:
    """Length (s) of the recording period a pNEUMA file name gives, ``None`` if not named so.

    ``20181024_d1_0830_0900.csv`` -> 1800.0.
    """
    try:
        name = parse_pneuma_filename(path)
    except ValueError:
        return None
    minutes = [int(t[:2]) * 60 + int(t[2:]) for t in (name.start, name.end)]
    return 60.0 * (minutes[1] - minutes[0])


class _Limits:
    """Bounds of the frame fields for one file (see the comment above)."""

    def __init__(self, path: Path):
        period = period_seconds(path)
        if period is None:
            self.t_hi = MAX_TIME_S
            self.t_note = f"the {MAX_TIME_S:g} s bound of a file not named like a recording"
        else:
            self.t_hi = period + PERIOD_SLACK_S
            self.t_note = (f"the {period:g} s period of the file name + {PERIOD_SLACK_S:g} s")
        self.lo = np.array([-90.0, -180.0, 0.0, -np.inf, -np.inf, 0.0])
        self.hi = np.array([90.0, 180.0, MAX_SPEED_KMH, np.inf, np.inf, self.t_hi])

    def line_error(self, frames: np.ndarray) -> _LineError | None:
        """[F, 6] frames of one line -> the error of its first value out of range, or None."""
        ok = (frames >= self.lo) & (frames <= self.hi)
        if ok.all():
            return None
        g, c = divmod(int(np.argmin(ok.ravel())), 6)
        k = 4 + 6 * g + c
        v = float(frames[g, c])
        name = POINT_FIELDS[c]
        if c == 5:
            what = f"negative time {v!r} s" if not v >= 0 else \
                f"time {v!r} s after {self.t_hi:g} s ({self.t_note})"
        elif c == 2:
            what = f"speed {v!r} km/h outside 0..{MAX_SPEED_KMH:g} km/h"
        else:
            what = (f"{'latitude' if c == 0 else 'longitude'} {v!r} outside "
                    f"{self.lo[c]:g}..{self.hi[c]:g} degrees")
        return _LineError(f"{name}_range", f"field {k + 1} ({_column_name(k)}): {what}")


def _fixed_range_error(tid: int, dist: float, avg: float,
                       plausible: bool = True) -> _LineError | None:
    """Range error of the fixed fields 1, 3, 4 (see the comment above), or None.

    The track id is always checked (it must fit the int64 column); the others only if
    ``plausible``.
    """
    if not 0 <= tid <= MAX_TRACK_ID:
        return _LineError("track_id_range", f"field 1 (track_id): track id {tid} outside "
                          f"0..{MAX_TRACK_ID} (int64)")
    if not plausible:
        return None
    if not dist >= 0:
        return _LineError("traveled_d_range",
                          f"field 3 (traveled_d): negative distance {dist!r} m")
    if not 0 <= avg <= MAX_SPEED_KMH:
        return _LineError("avg_speed_range", f"field 4 (avg_speed): {avg!r} km/h outside "
                          f"0..{MAX_SPEED_KMH:g} km/h")
    return None


def split_time_gaps(tracks: PneumaTracks, max_gap: float = MAX_GAP_S) -> PneumaTracks:
    """Split every track where consecutive frames are more than ``max_gap`` s apart (+ 1 us).

    A gap means the vehicle was not tracked in between; the pieces become separate tracks,
    so no resampling interpolates across the gap. The first piece keeps the track id; the
    later pieces get new ids above every id of the file, ``max(track_id) + 1, + 2, ...`` in
    file order, and ``raw_id`` keeps the id of the raw line. ``gap_splits`` counts the
    splits; the pieces keep the line's type, ``traveled_d`` and ``avg_speed`` (those of the
    whole track). Returns ``tracks`` itself when there is no gap. Vectorised (a few passes over the
    time column); the point arrays are shared, only the per-track arrays are rebuilt.
    """
    off, t = tracks.offsets, tracks.time
    if len(t) < 2:
        return tracks
    d = np.diff(t)
    inner = off[1:-1]
    d[inner[(inner > 0) & (inner < len(t))] - 1] = 0.0  # steps between two tracks: no gaps
    limit = max_gap + _GAP_EPS
    if not bool(d.max() > limit):  # also False for a NaN (no gap can be told there)
        return tracks
    cut = np.flatnonzero(d > limit) + 1  # first point of each later piece
    n_cut = np.bincount(np.searchsorted(off, cut, side="right") - 1, minlength=len(tracks))
    new_off = np.sort(np.concatenate([off, cut]))  # cuts are inside tracks: no ties with off
    owner = np.repeat(np.arange(len(tracks)), 1 + n_cut)
    first = np.ones(len(owner), dtype=np.bool_)
    first[1:] = owner[1:] != owner[:-1]
    n_new = len(cut)
    top = int(tracks.track_id.max())
    if top + n_new > MAX_TRACK_ID:
        raise ValueError(f"{tracks.source}: {n_new} pieces of tracks split at time gaps need "
                         f"new ids above {top}, past int64")
    ids = tracks.track_id[owner]
    ids[~first] = top + 1 + np.arange(n_new, dtype=np.int64)
    return PneumaTracks(
        track_id=ids, vtype=tracks.vtype[owner], traveled_d=tracks.traveled_d[owner],
        avg_speed=tracks.avg_speed[owner], offsets=new_off,
        **{name: getattr(tracks, name) for name in POINT_FIELDS},
        skipped=tracks.skipped, errors=tracks.errors, source=tracks.source,
        raw_id=tracks.raw_id[owner], gap_splits=tracks.gap_splits + n_new,
    )


# ------------------------------------------------------------- fast numeric decoding
#
# The frame fields of real files are plain decimals ("; 37.977391"). They are decoded here
# without a per-number Python or strtod call: the ';'-joined tails of many lines go through
# numpy as one byte buffer. Each field is at most 16 bytes, so it is read as two
# little-endian uint64 words ending at its separator; digits, the dot and the minus sign are
# told apart by their ASCII bits and the digits summed with the SWAR "8 digits in 3
# multiplications" trick. With mantissa m < 2**53 and k <= 15 decimals, ``m / 10**k`` is one
# correctly rounded IEEE division of two exact values, i.e. bit-identical to ``float(text)``.
# Any field outside that grammar (exponent, nan, > 16 bytes, odd blanks, empty, ...) sends
# its whole line to the exact per-line parser, which also writes the error messages.

_U64 = np.uint64
_ONES = _U64(0x0101010101010101)
_NIBBLES = _U64(0x0F0F0F0F0F0F0F0F)
_FIELD_BYTES = 16
_BATCH_BYTES = 1 << 20  # numeric text per vectorised batch (~1 MB: its arrays stay in cache)


def _byte_pair_table() -> np.ndarray:
    """[65536] bool: is the byte pair ``(x, y)`` (uint16 ``x | y << 8``) not allowed?

    Grammar of the joined tails: fields ``' '* '-'? digit+ ('.' digit+)?`` separated by
    ``';'``. Two dots in one field are caught later (their weights are no power of ten).
    """
    cls = {c: "d" for c in b"0123456789"}
    cls.update({ord(" "): "s", ord("-"): "m", ord("."): "p", ord(";"): ";"})
    ok = {("s", "s"), ("s", "d"), ("s", "m"), ("m", "d"), ("d", "d"), ("d", "p"),
          ("p", "d"), ("d", ";"), (";", "s"), (";", "d"), (";", "m")}
    bad = np.ones(1 << 16, dtype=np.bool_)
    for x, cx in cls.items():
        for y, cy in cls.items():
            if (cx, cy) in ok:
                bad[x | (y << 8)] = False
    return bad


def _keep_high_bytes(s: int) -> int:
    """uint64 mask keeping bytes ``s..7`` (little-endian byte j = bits 8j..8j+7)."""
    return 0 if s >= 8 else ((1 << 64) - 1) >> (8 * s) << (8 * s)


_BAD_PAIR = _byte_pair_table()
# A field of f bytes is the last f of the 16 bytes ending at its separator.
_MASK_HI = np.array([_keep_high_bytes(min(8, 16 - f)) for f in range(17)], dtype=np.uint64)
_MASK_LO = np.array([_keep_high_bytes(max(0, 8 - f)) for f in range(17)], dtype=np.uint64)


def _swar8(v: np.ndarray) -> np.ndarray:
    """uint64 words of 8 digit values (0..9, first digit in the lowest byte) -> integers."""
    v = (v * _U64(2561)) >> _U64(8)
    v = ((v & _U64(0x00FF00FF00FF00FF)) * _U64(6553601)) >> _U64(16)
    return ((v & _U64(0x0000FFFF0000FFFF)) * _U64(42949672960001)) >> _U64(32)


def _decode_fields(buf: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``';'``-separated plain decimals -> ``(values [n], bad [n] bool, separators [n-1])``.

    ``values[i]`` equals ``float(field_i)`` bit for bit wherever ``bad[i]`` is False;
    ``bad`` marks every field this decoder does not take (and possibly its neighbours),
    always those that end before byte 16 (callers put a dummy 16-byte field first, which
    saves copying the buffer into a padded one). ``separators``: byte offsets of the ';'.
    """
    size = len(buf)
    if size < _FIELD_BYTES:
        buf, size = buf + b" " * (_FIELD_BYTES - size), _FIELD_BYTES  # all fields bad anyway
    a = np.frombuffer(buf, dtype=np.uint8)
    sep = np.flatnonzero(a == 59)
    n = len(sep) + 1
    end = np.empty(n, dtype=np.int64)  # exclusive end (the separator) of every field
    end[:-1] = sep
    end[-1] = size
    flen = np.empty(n, dtype=np.int64)
    flen[0] = end[0]
    np.subtract(end[1:], end[:-1] + 1, out=flen[1:])
    bad = (flen > _FIELD_BYTES) | (end < _FIELD_BYTES)
    # Grammar: every adjacent byte pair, as uint16 lookups at even and odd offsets.
    pe = _BAD_PAIR[np.frombuffer(buf, dtype="<u2", count=size // 2)]
    po = _BAD_PAIR[np.frombuffer(buf, dtype="<u2", count=(size - 1) // 2, offset=1)]
    first_ok = size > 0 and a[0] in b"0123456789-"
    last_ok = size > 0 and a[-1] in b"0123456789"
    if pe.any() or po.any() or not first_ok or not last_ok:  # rare: find the fields
        pos = np.concatenate([np.flatnonzero(pe) * 2 + 1, np.flatnonzero(po) * 2 + 2])
        for p in (pos - 1, pos):  # both bytes of each bad pair
            bad[np.searchsorted(sep, p)] = True
        bad[0] |= not first_ok
        bad[-1] |= not last_ok
    # Unaligned uint64 view: word at byte i of ``pad`` = bytes i..i+7.
    # Unaligned uint64 view, word i = bytes i..i+7 (little-endian: byte i is the lowest,
    # whatever the machine's byte order).
    words = np.ndarray((size - 7,), dtype="<u8", buffer=buf, strides=(1,))
    fl = np.minimum(flen, _FIELD_BYTES)
    at = np.maximum(end, _FIELD_BYTES)
    hi = words[at - 16].astype(np.uint64, copy=False) & _MASK_HI[fl]  # bytes end-16..end-9
    lo = words[at - 8].astype(np.uint64, copy=False) & _MASK_LO[fl]  # bytes end-8..end-1
    # With the grammar checked, bit 4 marks digits; '.' (0x2e) is bit 1 without bit 4 and
    # '-' (0x2d) bit 0 without bit 4; blanks (0x20) and masked bytes have none of these.
    nh, nl = ~(hi >> _U64(4)), ~(lo >> _U64(4))
    dh, dl = ~nh & _ONES, ~nl & _ONES
    digits = (_swar8(hi & _NIBBLES & (dh * _U64(255))) * _U64(10**8)
              + _swar8(lo & _NIBBLES & (dl * _U64(255))))
    dot_h, dot_l = (hi >> _U64(1)) & nh & _ONES, (lo >> _U64(1)) & nl & _ONES
    # Dots per field (byte sums of the 0/1 bytes): more than one is not a number.
    bad |= ((dot_h * _ONES) >> _U64(56)) + ((dot_l * _ONES) >> _U64(56)) > 1
    dots = _swar8(dot_h) * _U64(10**8) + _swar8(dot_l)  # 10**decimals, 0 without a dot
    neg = ((hi & nh) | (lo & nl)) & _ONES != 0
    scale = np.maximum(dots, _U64(1))
    # Drop the dot's zero digit: integer part * 10**k + fraction.
    mant = np.where(dots == 0, digits, digits // (scale * _U64(10)) * scale + digits % scale)
    bad |= mant > _U64(1 << 53)
    vals = mant.astype(np.float64) / scale.astype(np.float64)  # 10**k, k <= 15: exact
    np.negative(vals, out=vals, where=neg)
    return vals, bad, sep


_BLANK = frozenset(b" \t\r\n")
_LEAD = b"0" * _FIELD_BYTES  # dummy first field of a batch buffer (see _decode_fields)
_NON_BLANK = re.compile(rb"[^ \t\r\n]")
_NOT_PLAIN = re.compile(rb"[^\x20-\x7e\t]")  # bytes that make the text path necessary
_BLANKS = re.compile(rb"[ \t]*")


class _Pending:
    """Fixed fields of a line whose tail waits in a batch."""

    __slots__ = ("entry", "tid", "type_s", "dist", "avg")

    def __init__(self, entry: list, tid: int, type_s: str, dist: float, avg: float):
        self.entry, self.tid, self.type_s, self.dist, self.avg = entry, tid, type_s, dist, avg


def _decode_batch(tails: list, pending: list[_Pending]) -> int:
    """Decode the tails of ``pending`` lines; fill ``entry[1]`` of every line that is fine.

    Returns the number of lines filled.
    """
    vals, bad, sep = _decode_fields(b";".join([_LEAD, *tails]))
    # Field j of the batch is field j+1 of the buffer; line i's last field ends at ends[i].
    ends = np.cumsum(np.array([len(t) + 1 for t in tails], dtype=np.int64)) + (len(_LEAD) - 1)
    stops = np.searchsorted(sep, ends)  # fields before the end of each line (lead excluded)
    vals, bad = vals[1:], bad[1:]
    bad_lines = set(np.searchsorted(stops, np.flatnonzero(bad), side="right").tolist())
    start = taken = 0
    for j, p in enumerate(pending):
        stop = int(stops[j])
        if j not in bad_lines and (stop - start) % 6 == 0:
            frames = vals[start:stop].reshape(-1, 6)
            t = frames[:, 5]
            if len(t) < 2 or bool((t[1:] > t[:-1]).all()):
                p.entry[1] = (p.tid, p.type_s, p.dist, p.avg, frames)
                p.entry[2] = None
                taken += 1
        start = stop
    return taken


class _GeneralPath:
    """Second tier: lines the canonical decoder does not take go through ``_decode_fields``.

    Collects the tails of such lines into batches of about ``_BATCH_BYTES`` (what the old
    reader did for every line); a line this decoder does not take either keeps
    ``parsed=None`` and is left to the exact per-line parser.
    """

    def __init__(self, data: bytearray):
        self.data, self.view = data, memoryview(data)
        self.tails: list = []
        self.pending: list[_Pending] = []
        self.n_bytes = self.tried = self.taken = 0

    def add(self, entry: list, s: int, e: int) -> None:
        data = self.data
        if self.tried >= 16 and 10 * self.taken < self.tried:  # the numbers are not plain
            return  # decimals (e.g. 17-digit reprs): leave every line to the exact parser
        head = _fixed_fields(data, s, e)
        if head is None:
            return
        i, tid, type_s, dist, avg = head
        # Same trimming as _parse_tail: strip, one trailing ';', strip.
        s = i + 1
        while s < e and data[s] in _BLANK:
            s += 1
        while e > s and data[e - 1] in _BLANK:
            e -= 1
        if e > s and data[e - 1] == 59:
            e -= 1
            while e > s and data[e - 1] in _BLANK:
                e -= 1
        if e <= s:
            return
        self.tails.append(self.view[s:e])
        self.pending.append(_Pending(entry, tid, type_s, dist, avg))
        self.n_bytes += e - s
        if self.n_bytes >= _BATCH_BYTES:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self.taken += _decode_batch(self.tails, self.pending)
            self.tried += len(self.pending)
        self.tails, self.pending, self.n_bytes = [], [], 0


# ------------------------------------------------------------ canonical fast path
#
# First tier, for the layout real pNEUMA files (and write_pneuma_csv) use throughout: every
# frame field is ``"; " "-"? digit{1,4} "." digit{0,6}`` followed by ';'. Fields are found by
# their dot, not by their separators: a byte marker of '.' viewed as uint32 words has at most
# one dot per 4-byte word in such a line (two frame dots are >= 5 bytes apart), so one
# ``np.flatnonzero`` over words (not bytes) lists every dot. Around the dot at byte p two
# little-endian uint64 words are cut from the file's aligned words by funnel shifts:
# ``A`` = bytes p-8..p-1 (separator, sign and integer digits at its top) and ``B`` =
# bytes p+1..p+7 (fraction digits and the ';' at its bottom). In both, digits are told from
# other bytes with one add (x ^ '0' is 0..9 for a digit; + 0x76 sets bit 7 for any other
# ASCII byte); the lowest non-digit of B ends the fraction and must be ';', the highest
# non-digit of A starts the integer part and must be the ' ' of "; " or the '-' of "; -".
# Both parts go through the SWAR digit sums as ``I`` and ``F * 10**(8-k)`` (k decimals), so
# ``(I * 10**8 + F * 10**(8-k)) / 10**8`` is one IEEE division of two exact integers below
# 2**53: the correctly rounded value of the text, i.e. bit-identical to ``float(text)``.
# A line is taken only if its valid dots tile its frame fields exactly (see _canon_line);
# anything else (other spacing, integers without a dot, exponents, long numbers, errors)
# goes to the second tier and the exact parser, which also write the error messages.

_PAD = 8  # zero bytes before the file in its buffer (word j-1 exists for every dot)
_CHUNK_BYTES = 1 << 17  # lines are decoded in groups of about this many bytes:
# one numpy pass per step over ~128 KB keeps every temporary in cache
_U32 = np.uint32
_C30 = _U64(0x3030303030303030)  # '0' in every byte
_C76 = _U64(0x7676767676767676)  # + 0x76 sets bit 7 of a byte x ^ '0' that is not a digit
_C80 = _U64(0x8080808080808080)
_C0B = _U64(0x0B0B0B0B0B0B0B0B)  # ';' ^ '0' in every byte
_M16 = _U64(0x00FF00FF00FF00FF)
_M32 = _U64(0x0000FFFF0000FFFF)
_K1, _K2, _K3 = _U64(2561), _U64(6553601), _U64(42949672960001)  # SWAR digit-sum factors
_K1W, _K2W, _M16W = _U32(2561), _U32(6553601), _U32(0x00FF00FF)
_SH = {n: _U64(n) for n in (7, 8, 16, 32, 40, 48, 64)}
_SH8W, _SH16W = _U32(8), _U32(16)
_INT_LO = _U64(1 << 31)  # highest non-digit of A at byte 3..6: 1..4 integer digits
_INT_SPAN = _U64((1 << 56) - (1 << 31))
_SEMI_SP = _U64(0x203B)  # bytes ';', ' ' (little-endian)
_SEMI_SP_MINUS = _U64(0x2D203B)  # bytes ';', ' ', '-'
_E8 = _U64(10**8)
_SIGN = _U64(1 << 63)


def _canon_batch(buf: np.ndarray, words: np.ndarray, h0: int,
                 h1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dots in the 4-byte words ``h0..h1`` of ``buf`` -> (byte position, value, valid).

    ``words`` is ``buf`` viewed as uint64 (``buf`` is 8-byte aligned and has >= 24 zero bytes
    after the text). ``value[i]`` is ``float()`` of the field around dot ``i`` wherever
    ``valid[i]``; ``valid`` means the field is ``"; " "-"? digit{1,4} "." digit{0,6} ";"``.
    Only the lowest dot of each 4-byte word is looked at (enough for canonical lines; a line
    with more dots fails its tiling check). Written with in-place operations on few arrays:
    the cost is numpy passes over memory, so fewer and narrower passes are what makes it fast.
    """
    marks = (buf[4 * h0:4 * h1] == 46).view(_U32)
    pos = np.flatnonzero(marks != 0)
    d = marks[pos]
    d &= _U32(0) - d  # lowest dot: 1 << 8s
    s8 = d.astype(np.float32).view(np.int32)  # exponent field = 127 + 8s
    s8 >>= 23
    pos += h0
    pos <<= 5
    pos += s8
    pos -= 127  # 8 * byte position of the dot
    i = pos >> 6
    i -= 1  # word holding byte p-8
    sh = (pos & 63).view(_U64)
    w0 = words[:-2].take(i)
    w1 = words[1:-1].take(i)
    w2 = words[2:].take(i)
    r = _SH[64] - sh
    a = w0 >> sh
    w0 = w1 << r
    a |= w0  # bytes p-8..p-1
    b = w1 >> sh
    w2 <<= r
    b |= w2
    b >>= _SH[8]  # bytes p+1..p+7
    # Fraction: digits up to the lowest non-digit (byte k), which must be ';' (x ^ '0' ==
    # 0x0B). Byte 7 is zero, never a digit: t != 0 and k <= 7 (k == 7 fails the ';' test).
    b ^= _C30
    t = b + _C76
    t &= _C80
    u = t - _U64(1)
    u ^= t  # bits 0..8k+7
    np.bitwise_xor(b, _C0B, out=t)
    t &= u  # bytes 0..k-1: digit ^ 0x0B, byte k: 0 iff ';'
    u >>= _SH[8]  # bytes 0..k-1: the fraction digits
    ok = t <= u  # byte k of t is zero
    b &= u  # fraction digits in bytes 0..k-1
    # Integer part: digits above the highest non-digit (byte t), which must be 3..6.
    a ^= _C30
    t = a + _C76
    t &= _C80
    ok &= (t - _INT_LO) < _INT_SPAN
    h = t.view(np.int64).astype(np.float64).view(np.int64)
    h >>= 52  # 1023 + 8t + 7
    hp1 = (h - 1022).view(_U64)
    dig = a >> hp1
    dig <<= hp1  # integer digits, at the top of the word
    a ^= _C30
    h -= 1086
    np.negative(h, out=h)  # 63 - (8t + 7): moves byte t to byte 7
    a <<= h.view(_U64)
    ok &= ((a >> _SH[48]) == _SEMI_SP) | ((a >> _SH[40]) == _SEMI_SP_MINUS)
    a <<= _SH[7]
    a &= _SIGN  # bit 0 of byte t: 1 for '-', 0 for ' '
    # SWAR digit sums: F * 10**(8-k) over 8 bytes, I over the top 4 bytes (uint32).
    b *= _K1
    b >>= _SH[8]
    b &= _M16
    b *= _K2
    b >>= _SH[16]
    b &= _M32
    b *= _K3
    b >>= _SH[32]
    dig >>= _SH[32]
    v = dig.astype(_U32)
    v *= _K1W
    v >>= _SH8W
    v &= _M16W
    v *= _K2W
    v >>= _SH16W
    m = v.astype(_U64)
    m *= _E8
    m += b
    val = m.view(np.int64).astype(np.float64)
    val /= 1e8
    bits = val.view(_U64)
    bits |= a
    pos >>= 3
    return pos, val, ok


def _canon_line(data: bytearray, buf: np.ndarray, dots: tuple, s: int,
                e: int) -> tuple | None:
    """Line bytes ``s..e`` -> ``(track id, type, traveled_d, avg_speed, (a, b))``: its frame
    values are ``dots[1][a:b]`` (frame-major); the store checks their times.

    ``None`` when the line is not entirely canonical. The frame fields are taken only if the
    valid dots between the 4th ';' (at p4) and the last ';' (at q, followed by blanks only)
    number exactly one less than the ';' in ``p4..q``: every valid dot owns the ';' before
    its field and the one after it, with only digits, one blank and a sign between, so
    ``n`` valid dots need ``n + 1`` distinct ';' and reach that minimum only if consecutive
    fields share their separator, the first starts at p4 and the last ends at q. Then no
    byte of ``p4..q`` is outside a checked field: no field was skipped or misread.
    """
    head = _fixed_fields(data, s, e)
    if head is None:
        return None
    p4 = head[0]
    q = data.rfind(b";", p4, e)
    if _BLANKS.fullmatch(data, q + 1, e) is None:
        return None
    pos, val, ok = dots
    a, b = np.searchsorted(pos, (p4, q)).tolist()
    n = b - a
    if n == 0 or n % 6 or not ok[a:b].all() or np.count_nonzero(buf[p4:q + 1] == 59) != n + 1:
        return None
    return (*head[1:], (a, b))


def _fixed_fields(data, s: int, e: int) -> tuple[int, int, str, float, float] | None:
    """Line bytes ``s..e`` -> (byte offset of its 4th ';', track id, type, traveled_d,
    avg_speed), or ``None`` if the fixed fields are not plain ASCII or do not parse (the
    line is left to the exact parser, which names the error)."""
    p4 = s - 1
    for _ in range(4):
        p4 = data.find(b";", p4 + 1, e)
        if p4 < 0:
            return None
    if _NOT_PLAIN.search(data, s, p4) is not None:  # the rest is plain once checked
        return None
    tid_s, type_s, dist_s, avg_s = data[s:p4].decode("ascii").split(";")
    try:
        tid, dist, avg = _parse_fixed(tid_s, dist_s, avg_s)
    except _LineError:
        return None
    return p4, tid, type_s.strip(), dist, avg


def _read_padded(path: Path) -> tuple[bytearray, np.ndarray, int, int] | None:
    """File -> (buffer, its uint8 view, start, end of the text); None if empty.

    The text sits at ``_PAD`` in a zero-padded, 8-byte aligned ``bytearray`` (``find`` and
    ``rfind`` work on it, numpy views it without a copy); the file is read straight into it.
    """
    size = path.stat().st_size
    if size == 0:
        return None
    data = bytearray(_PAD + size + 24 + (-size) % 8)
    with open(path, "rb") as fh:
        got = fh.readinto(memoryview(data)[_PAD:_PAD + size])
    if got != size:  # file changed while reading: take what the text path sees instead
        return None
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.ctypes.data % 8:  # not expected from malloc; keep the uint64 view aligned
        data = bytearray(data)
        buf = np.frombuffer(data, dtype=np.uint8)
    return data, buf, _PAD, _PAD + size


def _open_text(path: Path) -> tuple[object, np.ndarray, int, int] | None:
    """File -> (bytes-like with ``find``, its uint8 view, start, end of the text).

    A read-only memory map where possible: the page cache is used in place, without the
    copy and the page faults of a fresh buffer as large as the file (as costly as decoding
    it on a loaded machine). Small or unmappable files are read into a padded buffer.
    """
    import mmap

    size = path.stat().st_size
    if size < 4096:
        return _read_padded(path)
    try:
        with open(path, "rb") as fh:
            if hasattr(mmap, "MAP_POPULATE"):  # Linux: map every page in one call
                mm = mmap.mmap(fh.fileno(), 0, flags=mmap.MAP_SHARED | mmap.MAP_POPULATE,
                               prot=mmap.PROT_READ)
            else:
                mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        return _read_padded(path)
    if len(mm) != size:
        mm.close()
        return _read_padded(path)
    return mm, np.frombuffer(mm, dtype=np.uint8), 0, size


def _group_dots(buf: np.ndarray, words: np.ndarray, lo: int,
                hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_canon_batch` over bytes ``lo..hi``; near the end of an unpadded text (a memory
    map), over a zero-padded copy of the range laid out like the file (same byte offsets
    modulo 8), so that the words after the last dot exist."""
    h0, h1 = lo // 4, -(-hi // 4)
    if 4 * h1 <= 8 * (len(words) - 2) and lo >= 16:
        return _canon_batch(buf, words, h0, h1)
    base = max(0, (lo // 8 - 1) * 8)
    seg = np.zeros(hi - base + 40 + (-(hi - base)) % 8, dtype=np.uint8)
    seg[8:8 + hi - base] = buf[base:hi]  # 8 more zero bytes in front: word i-1 exists
    pos, val, ok = _canon_batch(seg, seg.view(_U64), (lo - base + 8) // 4,
                                -(-(hi - base + 8) // 4))
    pos += base - 8
    return pos, val, ok


def _byte_entries(data, buf: np.ndarray, start: int, end: int, where: str,
                  store: _FrameStore, kernel=None) -> list[list] | None:
    """Raw file in its padded buffer -> ``[lineno, parsed or None, span]`` per data line.

    ``parsed`` is what :func:`_parse_line` returns, from the first tier (the compiled
    ``kernel`` if given, else the canonical decoder) or the second tier; lines neither
    takes keep ``parsed=None`` and their ``(start, end)`` byte
    span for the exact parser. ``None`` unless every line is plain ASCII broken by '\\n' or
    '\\r\\n' only: otherwise ``str.splitlines`` could break lines differently, and the file
    is read by the text path instead. Bytes inside canonical fields are plain by
    construction, so only the rest of each line is checked.
    """
    h = data.find(b"\n", start, end)
    h = end if h < 0 else h
    try:
        head = data[start:h].decode("utf-8")
    except UnicodeDecodeError:
        return None
    if head.endswith("\r"):
        head = head[:-1]
    if head and head.splitlines() != [head]:
        return None
    _check_header(head, where)
    words = np.frombuffer(buf, dtype=_U64, count=len(buf) // 8)
    entries: list[list] = []
    groups: list[tuple[int, int, list[list]]] = []  # (first byte, end, lines) of each group
    group: list[list] = []
    s, lineno, g0 = h + 1, 2, h + 1
    while s < end:
        e = data.find(b"\n", s, end)
        nxt = end if e < 0 else e + 1
        e = end if e < 0 else e
        if e > s and data[e - 1] == 13:
            e -= 1
        if _NON_BLANK.search(data, s, e) is not None:
            entry = [lineno, None, (s, e)]
            entries.append(entry)
            group.append(entry)
        lineno += 1
        s = nxt
        if group and (s - g0 >= _CHUNK_BYTES or s >= end):
            groups.append((g0, s, group))
            group = []
        if not group:
            g0 = s
    general = _GeneralPath(data)
    for g0, g1, group in groups:
        dots = None if kernel is not None else _group_dots(buf, words, g0, g1)
        for entry in group:
            a, b = entry[2]
            if kernel is not None:
                head = _fixed_fields(data, a, b)
                block = None if head is None else store.put_text(kernel, data, head[0] + 1, b)
                parsed = None if block is None else (*head[1:], block)
            else:
                head = _canon_line(data, buf, dots, a, b)
                block = None if head is None else store.put_dots(dots[1], *head[4])
                parsed = None if block is None else (*head[:4], block)
            if parsed is not None:
                entry[1] = parsed
                entry[2] = None
                continue
            if _NOT_PLAIN.search(data, a, b) is not None:
                return None
            general.add(entry, a, b)
    general.flush()
    return entries


_SURROGATE = re.compile("[\udc80-\udcff]")  # bytes that were not UTF-8 (surrogateescape)


def _text_lines(path: Path) -> tuple[list[str], bool]:
    """Lines of a file as ``str.splitlines`` gives them, and whether some were not UTF-8.

    Invalid UTF-8 is decoded with ``surrogateescape`` (each bad byte one lone surrogate, so
    the line is named by :func:`_not_utf8`), line by line: only the lines with such bytes
    take the wider string form, never the whole file.
    """
    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None:
        del raw  # only the decoded text from here on
        return text.splitlines(), False
    # '\n' always ends a line and splitlines is local, so splitting the bytes on it first and
    # each piece (with its '\n') after gives the lines of the whole text.
    pieces = raw.split(b"\n")
    del raw
    lines: list[str] = []
    last = len(pieces) - 1
    for i, piece in enumerate(pieces):
        text = piece.decode("utf-8", errors="surrogateescape")
        lines.extend((text if i == last else text + "\n").splitlines())
    return lines, True


def _not_utf8(line: str) -> str:
    m = _SURROGATE.search(line)
    col = m.start() + 1 if m else 0
    byte = ord(m.group()) - 0xDC00 if m else 0
    return (f"not UTF-8 text: byte 0x{byte:02x} at character {col} (a raw pNEUMA file is "
            "plain text; binary or otherwise encoded?)")


def _close(data: object) -> None:
    """Close a memory map now if nothing views it any more (else it closes when collected)."""
    close = getattr(data, "close", None)
    if close is not None:
        try:
            close()
        except BufferError:
            pass


class _Block:
    """Frames of a canonical line, already stored in :attr:`_FrameStore.out` columns.

    ``out_of_range``: some value is outside the limits (the line's error is then named by
    :meth:`_Limits.line_error`); ``gap``: some time step exceeds the gap limit.
    """

    __slots__ = ("start", "n", "out_of_range", "gap")

    def __init__(self, start: int, n: int, out_of_range: bool = False, gap: bool = False):
        self.start, self.n, self.out_of_range, self.gap = start, n, out_of_range, gap

    def __len__(self) -> int:
        return self.n


class _FrameStore:
    """The output columns, filled while the decoded text is still in cache.

    ``out`` is ``[6, bound]``, ``bound`` = one frame per 32 bytes of file (real frames take
    about 56; a line that does not fit any more goes to the second tier, which is only
    slower); ``np.empty`` only reserves it, so the pages never written cost nothing.
    Canonical lines are copied in as they are decoded (their decoded values are then
    dropped, so the decoder's buffers are reused instead of piling up), and when every kept
    line is such a block, in order, the result is a view of ``out``.
    """

    def __init__(self, size: int, limits: _Limits | None = None,
                 gap_limit: float | None = None):
        self.out = np.empty((6, size // 32 + 1), dtype=np.float64)
        self.at = 0
        self.limits, self.gap_limit = limits, gap_limit
        # what the compiled kernel checks: [lo..., hi...] per column, and the gap limit
        self.bounds = None if limits is None else np.concatenate([limits.lo, limits.hi])
        self.gap_value = math.inf if gap_limit is None else float(gap_limit)

    def put_text(self, kernel, data, s: int, e: int) -> _Block | None:
        """Frame fields in bytes ``s..e`` of ``data`` (a line after its 4th ';') -> a block,
        through the compiled kernel, or None when it declines the line (see
        ``_pneuma_kernel.c``: anything but plain numbers in groups of 6 with increasing
        times, or no room): the line goes to the other tiers, which name any error. The
        same checks as :meth:`put_dots` (times, ranges, gaps) run as the values are stored.
        """
        got = kernel.decode_frames(data, s, e, self.out, self.at, self.bounds, self.gap_value)
        if got is None:
            return None
        n, bad, gap = got
        block = _Block(self.at, n, bad, gap)
        self.at += n
        return block

    def put_dots(self, vals: np.ndarray, a: int, b: int) -> _Block | None:
        """Frame-major values ``vals[a:b]`` of a canonical line -> a block of columns, or None
        (no room, or times not strictly increasing: the line goes to the other tiers).

        The copies, the time, range and gap checks run on the line's columns while they are
        in cache (a few passes over 1/6 of the values each).
        """
        n = (b - a) // 6
        at = self.at
        if at + n > self.out.shape[1]:
            return None
        out = self.out
        for c in range(6):
            np.copyto(out[c, at:at + n], vals[a + c:b:6])
        gap = False
        if n > 1:
            t = out[5, at:at + n]
            d = t[1:] - t[:-1]
            if not d.min() > 0:  # canonical values are finite: same as t[1:] > t[:-1]
                return None
            gap = self.gap_limit is not None and bool(d.max() > self.gap_limit)
        bad = False
        lim = self.limits
        if lim is not None:
            for r in _RANGE_ROWS:
                x = out[r, at:at + n]
                if not (x.min() >= lim.lo[r] and x.max() <= lim.hi[r]):
                    bad = True
                    break
        self.at = at + n
        return _Block(at, n, bad, gap)

    def columns(self, chunks: list) -> np.ndarray:
        """[6, P] columns of the kept lines' frames (``_Block`` or ``[F, 6]`` arrays)."""
        total = sum(len(c) for c in chunks)
        if chunks and all(isinstance(c, _Block) for c in chunks) and chunks[0].start == 0 \
                and chunks[-1].start + chunks[-1].n == total:
            return self.out[:, :total]  # blocks in order without gaps
        out = np.empty((6, total), dtype=np.float64)
        at = 0
        for c in chunks:
            if isinstance(c, _Block):
                out[:, at:at + c.n] = self.out[:, c.start:c.start + c.n]
            else:
                out[:, at:at + len(c)] = c.T  # block by block: each one is small
            at += len(c)
        return out


PURE_READER_ENV = "LASIL_PYG_PURE_READER"
"""Set to ``1`` to make :func:`read_pneuma_csv` use its numpy decoders, not the compiled one."""


def reader_kernel(kernel: bool | None = None):
    """The compiled decoder :func:`read_pneuma_csv` uses for ``kernel``, or None (numpy).

    ``None``: the compiled module when it is built, unless the environment variable
    :data:`PURE_READER_ENV` is set (to anything but ``""`` or ``"0"``); ``False``: none;
    ``True``: the compiled module, ``ImportError`` when it was not built.
    """
    if kernel is None:
        return None if os.environ.get(PURE_READER_ENV, "") not in ("", "0") else _KERNEL
    if not kernel:
        return None
    if _KERNEL is None:
        raise ImportError("lasil_pyg.data._pneuma_kernel is not built (no C compiler when "
                          "the package was installed?); reinstall with one, or "
                          "python setup.py build_ext --inplace")
    return _KERNEL


def read_pneuma_csv(path: str | Path, strict: bool = True, max_gap: float | None = MAX_GAP_S,
                    check_ranges: bool = True, kernel: bool | None = None) -> PneumaTracks:
    """Read one raw pNEUMA file (see the module docstring for the rules).

    Plain-ASCII files go through fast decoders: the compiled kernel when it is built
    (``_pneuma_kernel.c``: every line of plain numbers), else a vectorised one for
    canonical lines (``"; "`` separators, at most 4 integer digits and 6 decimals per frame
    field, as in the real files) that finds fields by their dot; other lines through a
    general fixed-point decoder; lines none takes, and files with other characters, use
    the exact per-line parser. All give the same values bit for bit and the same errors.

    Args:
        path: the raw CSV file.
        strict: raise on the first malformed line (default); else skip it and record it.
        max_gap: split tracks at time steps above this (s, :func:`split_time_gaps`);
            ``None`` keeps every line one track.
        check_ranges: check the value ranges the format implies (default); ``False`` only
            for files that are not recordings (e.g. parser tests with arbitrary numbers);
            track ids must fit int64 either way.
        kernel: use the compiled decoder (see :func:`reader_kernel`): ``None`` (default)
            when it is built and :data:`PURE_READER_ENV` is not set, ``False`` never (the
            numpy decoders), ``True`` always (``ImportError`` when it is not built).

    Returns:
        the file's :class:`PneumaTracks` (tracks in file order).
    """
    compiled = reader_kernel(kernel)
    path = Path(path)
    where = str(path)
    limits = _Limits(path)
    gap_limit = None if max_gap is None else max_gap + _GAP_EPS
    raw = _open_text(path)
    entries = None
    data: object = b""
    store = _FrameStore(0)
    if raw is not None:
        data, buf, start, end = raw
        raw = None  # the memory map can only be closed once nothing views it
        store = _FrameStore(end - start, limits if check_ranges else None, gap_limit)
        try:
            entries = _byte_entries(data, buf, start, end, where, store, compiled)
        finally:
            del buf
        if entries is None:
            _close(data)
    undecodable = False
    if entries is None:
        store = _FrameStore(0)
        data = b""  # not needed by the text path
        lines, undecodable = _text_lines(path)
        if not lines:
            raise ValueError(f"{where}:1: empty file (expected the header line)")
        if undecodable and _SURROGATE.search(lines[0]) is not None:
            raise ValueError(f"{where}:1: {_not_utf8(lines[0])}")
        _check_header(lines[0], where)
        entries = [[lineno, None, line] for lineno, line in enumerate(lines[1:], start=2)
                   if line.strip()]
        del lines
    any_gap = False
    skipped: dict[str, int] = {}
    errors: list[str] = []
    tids: list[int] = []
    codes: list[int] = []
    dists: list[float] = []
    avgs: list[float] = []
    chunks: list = []
    seen: dict[int, int] = {}
    for lineno, parsed, line in entries:
        try:
            if parsed is None:
                if isinstance(line, tuple):  # span of an ASCII line of data
                    line = data[line[0]:line[1]].decode("ascii")
                elif undecodable and _SURROGATE.search(line) is not None:
                    raise _LineError("not_utf8", _not_utf8(line))
                parsed = _parse_line(line)
            tid, type_s, dist, avg, frames = parsed
            key = _norm_type(type_s)
            if key in NON_VEHICLE_TYPES:
                reason = NON_VEHICLE_TYPES[key]
                skipped[reason] = skipped.get(reason, 0) + 1
                continue
            if key not in _TYPE_CODES:
                raise _LineError("unknown_type", f"field 2 (type): unknown vehicle type "
                                 f"{type_s!r} (known: {', '.join(PNEUMA_TYPE_NAMES)})")
            err = _fixed_range_error(tid, dist, avg, check_ranges)
            if err is None and check_ranges:
                if isinstance(frames, _Block):
                    if frames.out_of_range:
                        err = limits.line_error(
                            store.out[:, frames.start:frames.start + frames.n].T)
                else:
                    err = limits.line_error(frames)
            if err is not None:
                raise err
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
        if gap_limit is not None and not any_gap:
            if isinstance(frames, _Block):
                any_gap = frames.gap
            elif len(frames) > 1:  # the same steps split_time_gaps computes
                any_gap = bool((np.diff(frames[:, 5]) > gap_limit).any())
        tids.append(tid)
        codes.append(_TYPE_CODES[key])
        dists.append(dist)
        avgs.append(avg)
        chunks.append(frames)
    del entries
    _close(data)
    del data
    lens = np.array([len(c) for c in chunks], dtype=np.int64)
    offsets = np.zeros(len(chunks) + 1, dtype=np.int64)
    np.cumsum(lens, out=offsets[1:])
    cols = store.columns(chunks)
    del chunks, store
    tracks = PneumaTracks(
        track_id=np.array(tids, dtype=np.int64), vtype=np.array(codes, dtype=np.int8),
        traveled_d=np.array(dists), avg_speed=np.array(avgs), offsets=offsets,
        **{name: cols[c] for c, name in enumerate(POINT_FIELDS)},
        skipped=skipped, errors=errors, source=where,
    )
    # Lines without a step above the gap limit: split_time_gaps would return tracks as is.
    return split_time_gaps(tracks, max_gap) if any_gap else tracks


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
_MAX_GRID = 2.0**52  # grid indices stay exact and far from int64 overflow
_MAX_UPSAMPLE = 64  # grid points per input point (plus 2**20) before resampling refuses


def _grid_range(t0: np.ndarray, t1: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """First and last grid index k with k*dt inside [t0, t1] (element-wise)."""
    k0 = np.ceil(np.asarray(t0) / dt - _GRID_EPS).astype(np.int64)
    k1 = np.floor(np.asarray(t1) / dt + _GRID_EPS).astype(np.int64)
    return k0, k1


def _check_grid(t0: np.ndarray, t1: np.ndarray, dt: float) -> None:
    if not (np.abs(t0) <= _MAX_GRID * dt).all() or not (np.abs(t1) <= _MAX_GRID * dt).all():
        raise ValueError(f"resampling: track times must be finite and within "
                         f"+-{_MAX_GRID * dt:g} s")


def _check_count(total: int, n: int) -> None:
    """One bad time value must not size an array: refuse > 64 grid points per point."""
    if total > _MAX_UPSAMPLE * n + (1 << 20):
        raise ValueError(f"resampling: {total} grid points for {n} points (more than "
                         f"{_MAX_UPSAMPLE} per point): a time gap or a bad time value? "
                         "(read_pneuma_csv splits tracks at gaps)")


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
    _check_grid(time[:1], time[-1:], dt)
    k0, k1 = _grid_range(time[0], time[-1], dt)
    _check_count(max(int(k1) - int(k0) + 1, 0), len(time))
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

    Interpolates across every step of a track, however long: a track with a gap (the vehicle
    not tracked) must be split first (:func:`split_time_gaps`; :func:`read_pneuma_csv` does).
    Refuses (``ValueError``) more than 64 grid points per input point (plus 2**20) and times
    beyond 2**52 steps, so one bad time value cannot size an array.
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
    _check_grid(t0[has], t1[has], dt)
    k0, k1 = _grid_range(t0, t1, dt)
    cnt = np.where(has, np.maximum(k1 - k0 + 1, 0), 0)
    _check_count(int(cnt.sum()), len(time))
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
