"""The prepared cache: one recording period as flat, memory-mappable numpy arrays.

Layout on disk (written by ``lasil-pyg prepare``, read everywhere else)::

    CACHE/
      manifest.json            CacheManifest: version, feature layout, split, periods, drops
      network.net.xml[.gz]     the SUMO network the cache was matched on
      periods/<period_id>/     one PeriodData, one .npy per field (+ lights.npz)

A period holds every vehicle of one raw file, resampled to ``STEP_DT`` (0.4 s) on the
period's global step grid ``t = step * STEP_DT`` (period time, s since the file start).
Each vehicle is observed on one contiguous run of steps ``[first_step, first_step + n_steps)``
and its points are stored contiguously in the point arrays starting at ``offset``.
Routes are stored as centre-line polylines resampled every ``route_ds`` metres
(ragged, by ``route_offset``); ``prog`` is, for every point, the vehicle's route
progress: an index within its own route, found by the simulator's progress rule
(:meth:`lasil_pyg.scene.gathers.RouteArrays.advance`, the nearest route point ahead within the
distance driven) from its first point, so waypoints ahead are pure gathers
(:mod:`lasil_pyg.scene.gathers`) and a log replay has exactly this progress.

Field reference (``V`` vehicles, ``P`` points, ``M`` route points):

=============== ============== ==============================================================
field           shape / dtype  meaning
=============== ============== ==============================================================
track_id        [V] int64      id of the track in the raw file
vtype           [V] int8       index into ``constants.VEHICLE_TYPES``
first_step      [V] int32      first step observed
n_steps         [V] int32      number of consecutive steps observed (>= 1)
offset          [V] int64      index of the first point in the point arrays
pos             [P, 2] f32     position in network coordinates (m)
speed           [P] f32        speed (m/s)
edge            [P] int32      matched edge index, -1 when unknown
prog            [P] int32      route progress (index within the vehicle's route, see above)
route_offset    [V+1] int64    route points of vehicle v: route_offset[v]:route_offset[v+1]
route_xy        [M, 2] f32     route centre line, ``route_ds`` apart
route_width     [M] f32        road width at each route point (m)
route_edge      [M] int32      edge index of each route point
=============== ============== ==============================================================
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import NoReturn

import numpy as np

from lasil_pyg.constants import STEP_DT, VEHICLE_TYPES
from lasil_pyg.roads.schedule import LightSchedule
from lasil_pyg.scene.layout import FEATURE_LAYOUT_VERSION

CACHE_FORMAT_VERSION = 2
"""Version of the arrays' meaning. 2: ``prog`` follows the simulator's progress rule
(:meth:`lasil_pyg.scene.gathers.RouteArrays.advance`) from each track's first point; the
manifest stamps only the feature layout's version. Caches of another version are refused
with the instruction to prepare them again."""

_VEHICLE_FIELDS = {
    "track_id": np.int64,
    "vtype": np.int8,
    "first_step": np.int32,
    "n_steps": np.int32,
    "offset": np.int64,
}
_POINT_FIELDS = {"pos": np.float32, "speed": np.float32, "edge": np.int32, "prog": np.int32}
_ROUTE_FIELDS = {
    "route_offset": np.int64,
    "route_xy": np.float32,
    "route_width": np.float32,
    "route_edge": np.int32,
}


@dataclass
class PeriodData:
    """One recording period of the prepared cache (see module docstring for the fields)."""

    period_id: str
    n_total_steps: int
    track_id: np.ndarray
    vtype: np.ndarray
    first_step: np.ndarray
    n_steps: np.ndarray
    offset: np.ndarray
    pos: np.ndarray
    speed: np.ndarray
    edge: np.ndarray
    prog: np.ndarray
    route_offset: np.ndarray
    route_xy: np.ndarray
    route_width: np.ndarray
    route_edge: np.ndarray
    lights: LightSchedule
    dt: float = STEP_DT
    route_ds: float = 1.0

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Check every field's shape, range and consistency (see :func:`validate_period`).

        Raises:
            ValueError: ``period 'ID': field NAME[i] ...``, naming the first bad index
                (and, for point fields, its vehicle and track).
        """
        validate_period(self)

    # --------------------------------------------------------------- queries
    @property
    def n_vehicles(self) -> int:
        return len(self.track_id)

    @property
    def last_step(self) -> np.ndarray:
        """[V] last observed step (inclusive)."""
        return self.first_step + self.n_steps - 1

    @property
    def destination(self) -> np.ndarray:
        """[V, 2] final recorded position of each vehicle (its goal)."""
        return self.pos[self.offset + self.n_steps - 1]

    @property
    def route_length(self) -> np.ndarray:
        """[V] number of route points of each vehicle."""
        return np.diff(self.route_offset)

    def active_at(self, step: int) -> np.ndarray:
        """[n] indices of the vehicles observed at ``step``."""
        return np.flatnonzero((self.first_step <= step) & (step <= self.last_step))

    def point_index(self, veh: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Point-array indices for vehicles ``veh`` [n] at ``steps`` [n, k] (or [k]).

        Returns ``(index [n, k] int64, valid [n, k] bool)``; invalid entries index the
        vehicle's nearest observed point so gathers stay in range. The numpy face of
        :meth:`lasil_pyg.scene.gathers.PeriodTensors.point_index` (the history gather of
        scenes and the simulator); the other gathers live there too.
        """
        from lasil_pyg.scene.gathers import as_tensor, period_tensors

        veh = as_tensor(np.ascontiguousarray(veh, dtype=np.int64).reshape(-1))
        steps = np.asarray(steps, dtype=np.int64)
        steps_t = as_tensor(np.ascontiguousarray(steps if steps.ndim == 2 else steps[None, :]))
        idx, valid = period_tensors(self).point_index(veh, steps_t)
        shape = (len(veh), steps.shape[-1])
        return idx.numpy().reshape(shape), valid.numpy().reshape(shape)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_tensors", None)  # the gathers' tensors: rebuilt on first use
        return state

    # ------------------------------------------------------------------ disk
    def save(self, directory: str | Path) -> None:
        """Write every field as ``<field>.npy`` plus ``lights.npz`` and ``meta.json``."""
        self.validate()
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        for name, dtype in {**_VEHICLE_FIELDS, **_POINT_FIELDS, **_ROUTE_FIELDS}.items():
            np.save(d / f"{name}.npy", np.ascontiguousarray(getattr(self, name), dtype=dtype))
        self.lights.save(d / "lights.npz")
        meta = {"period_id": self.period_id, "n_total_steps": int(self.n_total_steps),
                "dt": self.dt, "route_ds": self.route_ds, "format": CACHE_FORMAT_VERSION}
        (d / "meta.json").write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, directory: str | Path, mmap: bool = True) -> PeriodData:
        """Load a period written by :meth:`save` (arrays memory-mapped by default)."""
        d = Path(directory)
        meta_path = d / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{d}: not a prepared period (no meta.json)")
        meta = _read_versioned_json(meta_path)
        missing = [k for k in ("period_id", "n_total_steps", "dt", "route_ds") if k not in meta]
        if missing:
            raise ValueError(f"{meta_path}: missing field(s) {', '.join(missing)}")
        arrays = {}
        for name in {**_VEHICLE_FIELDS, **_POINT_FIELDS, **_ROUTE_FIELDS}:
            path = d / f"{name}.npy"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing field {name}")
            try:  # allow_pickle=False (numpy's default, stated): a field never runs code
                arrays[name] = np.load(path, mmap_mode="r" if mmap else None,
                                       allow_pickle=False)
            except (ValueError, OSError, EOFError) as err:
                raise ValueError(f"{path}: field {name} is not a readable .npy array "
                                 f"({err})") from None
        period = cls(period_id=meta["period_id"], n_total_steps=meta["n_total_steps"],
                     lights=LightSchedule.load(d / "lights.npz"), dt=meta["dt"],
                     route_ds=meta["route_ds"], **arrays)
        try:
            period.validate()
        except ValueError as err:
            raise ValueError(f"{d}: {err}; the cache is corrupted or from another version: "
                             "prepare it again") from None
        return period


def _read_versioned_json(path: Path) -> dict:
    """A cache JSON object (meta.json, manifest.json) of this cache format.

    Raises:
        ValueError: not JSON, not an object, or another format (with what to do about it).
    """
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    if raw.get("format") != CACHE_FORMAT_VERSION:
        raise ValueError(f"{path}: cache format {raw.get('format')!r}, this version reads format "
                         f"{CACHE_FORMAT_VERSION} (the route progress `prog` is computed by the "
                         "simulator's rule since format 2); prepare the cache again with "
                         "`lasil-pyg prepare` (or `lasil-pyg synth`)")
    return raw


MAX_PLAUSIBLE_SPEED_MS = 70.0
"""Largest speed (m/s, 252 km/h) a prepared point may carry: no road vehicle in a city goes
faster. ``prepare`` caps recorded speeds at its ``max_speed`` rule (40 m/s) long before, so a
larger value means a corrupted or foreign cache."""
SPLITS = ("train", "test", "excluded")
_FLOAT_FIELDS = {"pos", "speed", "route_xy", "route_width"}


def _first(mask: np.ndarray) -> int:
    """Index of the first True of a non-empty-True ``mask``."""
    return int(np.flatnonzero(mask)[0])


def _check_period_id(pid: object, where: str) -> str:
    if not isinstance(pid, str) or not pid.strip() or pid in (".", "..") or any(
            c in pid for c in "/\\\0") or pid.startswith("."):
        raise ValueError(f"{where}: period id {pid!r} must be a plain folder name (not empty, "
                         "no '/', '\\', no leading '.')")
    return pid


def validate_period(p: PeriodData) -> None:
    """Every field of ``p`` in range and consistent with the others (vectorised).

    Checked: ``period_id`` a plain name; ``n_total_steps`` >= 0, ``dt`` and ``route_ds``
    finite and > 0; dtypes and shapes of every field; vehicles: ``n_steps`` >= 1, the
    observed steps inside ``[0, n_total_steps)``, ``offset`` exactly the running sum of
    ``n_steps`` (monotone, contiguous, covering all points), ``vtype`` a known type,
    ``track_id`` >= 0 and unique; routes: ``route_offset`` from 0, non-empty per vehicle, up
    to the route point count; ``route_xy`` finite, ``route_width`` finite and >= 0,
    ``route_edge`` in ``[-1, E)`` (``E`` = the light schedule's edge count, the network's);
    points: ``pos`` finite, ``speed`` finite in ``[0, MAX_PLAUSIBLE_SPEED_MS]``, ``edge`` in
    ``[-1, E)``, ``prog`` inside the point's own route.

    Raises:
        ValueError: ``period 'ID': field NAME[i] = VALUE (vehicle k, track t) ...`` for the
            first bad index.
    """
    from lasil_pyg.validation import check_float, check_int

    where = f"period {p.period_id!r}"
    _check_period_id(p.period_id, "period")

    def fail(msg: str) -> NoReturn:
        raise ValueError(f"{where}: {msg}")

    try:
        n_total = check_int(p.n_total_steps, 0)
    except ValueError as err:
        fail(f"field n_total_steps {err}")
    for name in ("dt", "route_ds"):
        try:
            check_float(getattr(p, name), 0.0, lo_open=True)
        except ValueError as err:
            fail(f"field {name} {err}")
    for name in {**_VEHICLE_FIELDS, **_POINT_FIELDS, **_ROUTE_FIELDS}:
        arr = getattr(p, name)
        if not isinstance(arr, np.ndarray):
            fail(f"field {name} must be a numpy array, got {type(arr).__name__}")
        kind = "f" if name in _FLOAT_FIELDS else "iu"
        if arr.dtype.kind not in kind:
            fail(f"field {name} has dtype {arr.dtype}, expected "
                 f"{'a float' if kind == 'f' else 'an integer'} type")
        ndim = 2 if name in ("pos", "route_xy") else 1
        if arr.ndim != ndim or (ndim == 2 and arr.shape[1] != 2):
            fail(f"field {name} must be {'[N, 2]' if ndim == 2 else '1-D'}, got shape "
                 f"{arr.shape}")
    v = len(p.track_id)
    for name in _VEHICLE_FIELDS:
        if len(getattr(p, name)) != v:
            fail(f"field {name} has {len(getattr(p, name))} rows, expected {v} vehicles")
    n_pts = len(p.pos)
    for name in ("speed", "edge", "prog"):
        if len(getattr(p, name)) != n_pts:
            fail(f"field {name} has {len(getattr(p, name))} rows, expected {n_pts} points")
    m = len(p.route_xy)
    for name in ("route_width", "route_edge"):
        if len(getattr(p, name)) != m:
            fail(f"field {name} has {len(getattr(p, name))} rows, expected {m} route points "
                 "(as route_xy)")
    if len(p.route_offset) != v + 1:
        fail(f"field route_offset has {len(p.route_offset)} entries, expected V+1 = {v + 1}")

    # vehicles
    n_steps = np.asarray(p.n_steps, dtype=np.int64)
    first = np.asarray(p.first_step, dtype=np.int64)
    offset = np.asarray(p.offset, dtype=np.int64)
    track = np.asarray(p.track_id, dtype=np.int64)
    vtype = np.asarray(p.vtype, dtype=np.int64)
    bad = n_steps < 1
    if bad.any():
        i = _first(bad)
        fail(f"field n_steps[{i}] = {n_steps[i]}: every vehicle needs >= 1 observed step")
    bad = first < 0
    if bad.any():
        i = _first(bad)
        fail(f"field first_step[{i}] = {first[i]} is negative")
    bad = first + n_steps > n_total
    if bad.any():
        i = _first(bad)
        fail(f"field first_step[{i}] + n_steps[{i}] = {first[i] + n_steps[i]} exceeds "
             f"n_total_steps {n_total}")
    expect = np.concatenate([[0], np.cumsum(n_steps)[:-1]]) if v else offset
    bad = offset != expect
    if bad.any():
        i = _first(bad)
        fail(f"field offset[{i}] = {offset[i]}, expected {expect[i]} (offsets must be the "
             "running sum of n_steps: each vehicle's points right after the previous one's)")
    total = int(n_steps.sum())
    if total != n_pts:
        fail(f"field n_steps sums to {total} points but the point arrays hold {n_pts}")
    bad = (vtype < 0) | (vtype >= len(VEHICLE_TYPES))
    if bad.any():
        i = _first(bad)
        fail(f"field vtype[{i}] = {vtype[i]} outside 0..{len(VEHICLE_TYPES) - 1}")
    bad = track < 0
    if bad.any():
        i = _first(bad)
        fail(f"field track_id[{i}] = {track[i]} is negative")
    if v > 1:
        order = np.argsort(track, kind="stable")
        dup = np.flatnonzero(track[order][1:] == track[order][:-1])
        if len(dup):
            i = int(order[dup + 1].min())
            fail(f"field track_id[{i}] = {track[i]} repeats an earlier vehicle's track id")

    # routes
    n_edges = p.lights.n_edges
    ro = np.asarray(p.route_offset, dtype=np.int64)
    if ro[0] != 0:
        fail(f"field route_offset[0] = {ro[0]}, expected 0")
    bad = np.diff(ro) < 1
    if bad.any():
        i = _first(bad)
        fail(f"field route_offset[{i + 1}] = {ro[i + 1]} <= route_offset[{i}] = {ro[i]}: "
             f"vehicle {i} (track {track[i]}) has an empty route")
    if int(ro[-1]) != m:
        fail(f"field route_offset[{v}] = {ro[-1]}, expected the route point count {m}")

    def route_fail(name: str, j: int, value: object, what: str) -> NoReturn:
        k = int(np.searchsorted(ro, j, side="right") - 1)
        fail(f"field {name}[{j}] = {value} (route of vehicle {k}, track {track[k]}) {what}")

    rxy = np.asarray(p.route_xy)
    bad = ~np.isfinite(rxy).all(axis=1)
    if bad.any():
        j = _first(bad)
        route_fail("route_xy", j, rxy[j].tolist(), "is not finite")
    rw = np.asarray(p.route_width)
    bad = ~(np.isfinite(rw) & (rw >= 0))
    if bad.any():
        j = _first(bad)
        route_fail("route_width", j, rw[j], "must be finite and >= 0 m")
    re_ = np.asarray(p.route_edge, dtype=np.int64)
    bad = (re_ < -1) | (re_ >= n_edges)
    if bad.any():
        j = _first(bad)
        route_fail("route_edge", j, re_[j], f"outside [-1, {n_edges}) (the network's edges)")

    # points
    def point_fail(name: str, i: int, value: object, what: str) -> NoReturn:
        k = int(np.searchsorted(offset, i, side="right") - 1)
        fail(f"field {name}[{i}] = {value} (vehicle {k}, track {track[k]}) {what}")

    pos = np.asarray(p.pos)
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        i = _first(bad)
        point_fail("pos", i, pos[i].tolist(), "contains NaN or inf")
    speed = np.asarray(p.speed)
    bad = ~(np.isfinite(speed) & (speed >= 0) & (speed <= MAX_PLAUSIBLE_SPEED_MS))
    if bad.any():
        i = _first(bad)
        point_fail("speed", i, float(speed[i]),
                   f"must be finite and in [0, {MAX_PLAUSIBLE_SPEED_MS:g}] m/s")
    edge = np.asarray(p.edge, dtype=np.int64)
    bad = (edge < -1) | (edge >= n_edges)
    if bad.any():
        i = _first(bad)
        point_fail("edge", i, edge[i], f"outside [-1, {n_edges}) (the network's edges)")
    if v:
        prog = np.asarray(p.prog, dtype=np.int64)
        limit = np.repeat(np.diff(ro), n_steps)
        bad = (prog < 0) | (prog >= limit)
        if bad.any():
            i = _first(bad)
            point_fail("prog", i, prog[i], f"outside its route's points [0, {limit[i]})")


@dataclass
class PeriodInfo:
    """Manifest entry of one period."""

    period_id: str
    day: str
    split: str  # "train" | "test" | "excluded"
    raw_file: str
    n_vehicles: int
    n_total_steps: int


@dataclass
class CacheManifest:
    """``manifest.json`` of a prepared cache."""

    periods: list[PeriodInfo]
    network: str  # file name inside the cache directory
    feature_layout: dict = field(default_factory=lambda: {"version": FEATURE_LAYOUT_VERSION})
    """Only the layout version: the arrays serve every layout size (see
    :meth:`~lasil_pyg.scene.layout.FeatureLayout.check_compatible`)."""
    vehicle_types: list[str] = field(default_factory=lambda: list(VEHICLE_TYPES))
    format: int = CACHE_FORMAT_VERSION
    dt: float = STEP_DT
    dropped: dict = field(default_factory=dict)  # reason -> count, over all files
    extra: dict = field(default_factory=dict)

    def split(self, name: str) -> list[str]:
        return [p.period_id for p in self.periods if p.split == name]

    def save(self, path: str | Path) -> None:
        check_network_name(self.network, path)
        tmp = Path(str(path) + ".tmp")
        tmp.write_text(json.dumps(asdict(self), indent=1))
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> CacheManifest:
        path = Path(path)
        if path.is_dir():
            path = path / "manifest.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no cache manifest; run `lasil-pyg prepare` first")
        raw = _read_versioned_json(path)
        if raw.get("vehicle_types") != list(VEHICLE_TYPES):
            raise ValueError(f"{path}: field vehicle_types {raw.get('vehicle_types')} differs from "
                             f"this version's {list(VEHICLE_TYPES)}")
        check_network_name(raw.get("network"), path)
        periods = raw.get("periods")
        if not isinstance(periods, list):
            raise ValueError(f"{path}: field periods must be a list")
        try:
            raw["periods"] = [PeriodInfo(**p) for p in periods]
        except TypeError as err:
            raise ValueError(f"{path}: field periods: {err}") from None
        try:
            manifest = cls(**raw)
        except TypeError as err:
            raise ValueError(f"{path}: {err}") from None
        manifest.validate(path)
        return manifest

    def validate(self, where: str | Path = "manifest.json") -> None:
        """Period entries unique, plainly named, in a known split, counts >= 0, ``dt`` > 0.

        Raises:
            ValueError: ``manifest.json: periods[i].FIELD ...``.
        """
        from lasil_pyg.validation import check_float, check_int

        seen: set[str] = set()
        for i, p in enumerate(self.periods):
            _check_period_id(p.period_id, f"{where}: periods[{i}]")
            if p.period_id in seen:
                raise ValueError(f"{where}: periods[{i}].period_id {p.period_id!r} is listed "
                                 "twice")
            seen.add(p.period_id)
            if p.split not in SPLITS:
                raise ValueError(f"{where}: periods[{i}].split {p.split!r} must be one of "
                                 f"{list(SPLITS)}")
            for name in ("n_vehicles", "n_total_steps"):
                try:
                    check_int(getattr(p, name), 0)
                except ValueError as err:
                    raise ValueError(f"{where}: periods[{i}].{name} {err}") from None
        try:
            check_float(self.dt, 0.0, lo_open=True)
        except ValueError as err:
            raise ValueError(f"{where}: field dt {err}") from None


def check_network_name(name: object, where: str | Path = "manifest.json") -> str:
    """``name`` if it is a safe ``network`` field: a relative path inside the cache folder.

    A manifest is data; letting it point at ``/etc/...`` or ``../../other`` would make a
    copied or edited cache silently load a network that is not part of it.

    Raises:
        ValueError: empty, absolute (POSIX or Windows, drive included) or leaving the
            folder with ``..``.
    """
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{where}: field network must be the cache's network file name, "
                         f"got {name!r}")
    posix, win = PurePosixPath(name), PureWindowsPath(name)
    if posix.is_absolute() or win.is_absolute() or win.drive or ".." in posix.parts \
            or ".." in win.parts:
        raise ValueError(f"{where}: field network {name!r} must be a relative path inside "
                         "the cache folder (no absolute path, no '..')")
    return name


class Cache:
    """A prepared cache directory: manifest, network path and lazily loaded periods."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.manifest = CacheManifest.load(self.root)
        self._periods: dict[str, PeriodData] = {}

    @property
    def network_path(self) -> Path:
        path = self.root / check_network_name(self.manifest.network, self.root / "manifest.json")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the cache's network file is missing")
        return path

    def period_ids(self, split: str | None = None) -> list[str]:
        if split is None:
            return [p.period_id for p in self.manifest.periods]
        return self.manifest.split(split)

    def period(self, period_id: str) -> PeriodData:
        """The period ``period_id``, loaded (memory-mapped) and validated on first use.

        Besides :meth:`PeriodData.validate`, the period must be the one its folder and the
        manifest say: same id, vehicle count and step count, ``dt`` as the manifest's.

        Raises:
            KeyError: no such period in the manifest.
            ValueError: a field out of range or inconsistent (named with its first bad index).
        """
        if period_id not in self._periods:
            known = self.period_ids()
            if period_id not in known:
                raise KeyError(f"{self.root}: no period {period_id!r}; known: {known}")
            d = self.root / "periods" / period_id
            period = PeriodData.load(d)
            info = next(p for p in self.manifest.periods if p.period_id == period_id)
            checks = (("period_id", period.period_id, period_id),
                      ("n_vehicles", period.n_vehicles, info.n_vehicles),
                      ("n_total_steps", period.n_total_steps, info.n_total_steps),
                      ("dt", float(period.dt), float(self.manifest.dt)))
            for name, got, want in checks:
                if got != want:
                    raise ValueError(f"{d}: {name} {got!r} differs from the manifest's "
                                     f"{want!r} (a copied, renamed or stale period?); prepare "
                                     "the cache again")
            self._periods[period_id] = period
        return self._periods[period_id]

    def validate(self) -> None:
        """Check the whole cache: the manifest, the network file and every period.

        Loading a period (:meth:`period`) already validates it; this walks all of them, e.g.
        after copying a cache.

        Raises:
            ValueError / FileNotFoundError: naming the file, period, field and first bad index.
        """
        self.manifest.validate(self.root / "manifest.json")
        _ = self.network_path
        for pid in self.period_ids():
            self.period(pid)
