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
(ragged, by ``route_offset``); ``prog`` is, for every point, the index (within the
vehicle's own route) of the nearest route point, so waypoints ahead are pure gathers.

Field reference (``V`` vehicles, ``P`` points, ``M`` route points):

=============== ============== ==============================================================
field           shape / dtype  meaning
=============== ============== ==============================================================
track_id        [V] int64      id of the track in the raw file
vtype           [V] int8       index into ``features.VEHICLE_TYPES``
first_step      [V] int32      first step observed
n_steps         [V] int32      number of consecutive steps observed (>= 1)
offset          [V] int64      index of the first point in the point arrays
pos             [P, 2] f32     position in network coordinates (m)
speed           [P] f32        speed (m/s)
edge            [P] int32      matched edge index, -1 when unknown
prog            [P] int32      nearest route point (index within the vehicle's route)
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

import numpy as np

from lasil_pyg.features import LAYOUT, STEP_DT, VEHICLE_TYPES
from lasil_pyg.roads.schedule import LightSchedule

CACHE_FORMAT_VERSION = 1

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
        """Raise ``ValueError`` naming the field when the arrays are inconsistent."""
        where = f"period {self.period_id!r}"
        v = len(self.track_id)
        for name in _VEHICLE_FIELDS:
            if len(getattr(self, name)) != v:
                raise ValueError(f"{where}: field {name} has {len(getattr(self, name))} rows, "
                                 f"expected {v} vehicles")
        p = len(self.pos)
        if self.pos.ndim != 2 or self.pos.shape[1] != 2:
            raise ValueError(f"{where}: field pos must be [P, 2], got {self.pos.shape}")
        for name in ("speed", "edge", "prog"):
            if len(getattr(self, name)) != p:
                raise ValueError(f"{where}: field {name} has {len(getattr(self, name))} rows, "
                                 f"expected {p} points")
        if v and (self.n_steps < 1).any():
            raise ValueError(f"{where}: field n_steps has vehicles with no observation")
        if v and (self.offset + self.n_steps > p).any():
            raise ValueError(f"{where}: field offset points past the end of the point arrays")
        if v and ((self.first_step < 0).any()
                  or (self.first_step + self.n_steps > self.n_total_steps).any()):
            raise ValueError(f"{where}: field first_step outside [0, n_total_steps)")
        if not np.isfinite(self.pos).all():
            raise ValueError(f"{where}: field pos contains NaN or inf")
        if len(self.route_offset) != v + 1:
            raise ValueError(f"{where}: field route_offset must have V+1 = {v + 1} entries")
        if v and (np.diff(self.route_offset) < 1).any():
            raise ValueError(f"{where}: field route_offset has a vehicle with an empty route")
        m = len(self.route_xy)
        if int(self.route_offset[-1]) != m or len(self.route_width) != m or len(
                self.route_edge) != m:
            raise ValueError(f"{where}: route arrays disagree in length")
        if v and (self.vtype.min() < 0 or self.vtype.max() >= len(VEHICLE_TYPES)):
            raise ValueError(f"{where}: field vtype outside 0..{len(VEHICLE_TYPES) - 1}")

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
        vehicle's nearest observed point so gathers stay in range.
        """
        veh = np.asarray(veh, dtype=np.int64)
        steps = np.asarray(steps, dtype=np.int64)
        steps = np.broadcast_to(steps, (len(veh),) + steps.shape[-1:])
        rel = steps - self.first_step[veh, None]
        valid = (rel >= 0) & (rel < self.n_steps[veh, None])
        rel = np.clip(rel, 0, self.n_steps[veh, None] - 1)
        return self.offset[veh, None] + rel, valid

    def window(self, veh: np.ndarray, step: int, n_past: int, n_future: int):
        """Recorded past and future around ``step`` for vehicles ``veh`` [n].

        Returns ``past [n, n_past, 2]`` (oldest first, last = ``step``), ``past_mask``,
        ``future [n, n_future, 2]`` (steps ``step+1 .. step+n_future``), ``future_mask``;
        positions are zero where the mask is False.
        """
        rel = np.arange(-n_past + 1, n_future + 1)
        idx, valid = self.point_index(veh, step + rel)
        xy = np.where(valid[..., None], self.pos[idx], 0.0).astype(np.float32)
        return xy[:, :n_past], valid[:, :n_past], xy[:, n_past:], valid[:, n_past:]

    def waypoints(self, veh: np.ndarray, prog: np.ndarray, n: int, spacing_m: float):
        """Route points ahead of route index ``prog`` [n] for vehicles ``veh`` [n].

        Returns ``xy [n, W, 2]``, ``width [n, W]`` and ``edge [n]`` (edge at ``prog``);
        waypoint k is ``(k + 1) * spacing_m`` metres ahead, clamped to the route's end.
        """
        veh = np.asarray(veh, dtype=np.int64)
        step = max(1, int(round(spacing_m / self.route_ds)))
        ahead = np.asarray(prog, dtype=np.int64)[:, None] + step * np.arange(1, n + 1)
        ahead = np.minimum(ahead, self.route_length[veh, None] - 1)
        idx = self.route_offset[veh, None] + ahead
        here = self.route_offset[veh] + np.minimum(prog, self.route_length[veh] - 1)
        return self.route_xy[idx], self.route_width[idx], self.route_edge[here]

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
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != CACHE_FORMAT_VERSION:
            raise ValueError(f"{meta_path}: cache format {meta.get('format')} != "
                             f"{CACHE_FORMAT_VERSION}; re-run lasil-pyg prepare")
        arrays = {}
        for name in {**_VEHICLE_FIELDS, **_POINT_FIELDS, **_ROUTE_FIELDS}:
            path = d / f"{name}.npy"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing field {name}")
            arrays[name] = np.load(path, mmap_mode="r" if mmap else None)
        period = cls(period_id=meta["period_id"], n_total_steps=meta["n_total_steps"],
                     lights=LightSchedule.load(d / "lights.npz"), dt=meta["dt"],
                     route_ds=meta["route_ds"], **arrays)
        period.validate()
        return period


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
    feature_layout: dict = field(default_factory=LAYOUT.to_dict)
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
        raw = json.loads(path.read_text())
        if raw.get("format") != CACHE_FORMAT_VERSION:
            raise ValueError(f"{path}: cache format {raw.get('format')} != {CACHE_FORMAT_VERSION}")
        if raw.get("vehicle_types") != list(VEHICLE_TYPES):
            raise ValueError(f"{path}: field vehicle_types {raw.get('vehicle_types')} differs from "
                             f"this version's {list(VEHICLE_TYPES)}")
        check_network_name(raw.get("network"), path)
        raw["periods"] = [PeriodInfo(**p) for p in raw["periods"]]
        return cls(**raw)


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
        LAYOUT.check_compatible(self.manifest.feature_layout, f"{self.root}/manifest.json")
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
        if period_id not in self._periods:
            known = self.period_ids()
            if period_id not in known:
                raise KeyError(f"{self.root}: no period {period_id!r}; known: {known}")
            self._periods[period_id] = PeriodData.load(self.root / "periods" / period_id)
        return self._periods[period_id]
