"""The synthetic pNEUMA generator: SUMO (through libsumo) -> raw pNEUMA files + ground truth.

Output layout (``OUT``)::

    raw/<date>_d1_<start>_<end>.csv      one raw pNEUMA file per (day, period)
    network.net.xml                      the net used (with its <location> geo-reference)
    ground_truth/<stem>.routes.json      per track: SUMO id, type, pool vType, its
                                         car-following model, edges driven; with
                                         --routes also depart_delay_s, moved_back_m and
                                         upstream_edges (how late / how far upstream of its
                                         recorded entry the vehicle entered, over how many
                                         edges prepended to its route; _retry_insertions)
    sumo/vtypes.add.xml, sumo/trips_day<d>.rou.xml   the SUMO inputs (reproducibility;
                                         with --routes: sumo/routes.rou.xml, the given
                                         demand with departLane="best", departSpeed="max")
    manifest.json                        seed, layout, splits, sizes, versions, population,
                                         SUMO counts per period

Each day is one SUMO run (its own seed): ``warmup_s`` of filling, then ``periods_per_day``
consecutive recording windows of ``period_minutes``; a window is a file, and its time 0 is
SUMO time ``sumo_time_at_file_start`` (so the net's ``tlLogic`` programs can be shifted
into file time). Positions are collected every SUMO step with libsumo subscriptions,
converted from SUMO's front bumper to the vehicle centre, interpolated onto the file's
frame grid ``t = k * frame_dt``, disturbed by drone-like AR(1) noise and written as lat/lon
through the net's geo-reference. A vehicle present at the window start appears with its
partial track, like real drone data; a vehicle that vanishes (teleport) starts a new track.
Same arguments and seed give byte-identical output.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time as _time
from dataclasses import asdict, dataclass, field
from datetime import date, timedelta
from pathlib import Path

import numpy as np

from lasil_pyg.data.pneuma import PneumaTracks, pneuma_filename, write_pneuma_csv
from lasil_pyg.features import VEHICLE_TYPES
from lasil_pyg.synth import drivers
from lasil_pyg.synth.demand import prepare_routes, read_departures, write_trips
from lasil_pyg.synth.netgen import build_grid_town, install_net
from lasil_pyg.synth.presets import PRESETS

BASE_DATE = date(2018, 10, 24)
"""Date of day 1 (the first pNEUMA day); day d is BASE_DATE + d - 1."""
DAY_START_MIN = 8 * 60
"""Clock time (minutes) of the first recording window of a day (08:00)."""

_POS, _ANGLE, _SPEED, _ACC, _ROAD, _DIST = 0x42, 0x43, 0x40, 0x72, 0x50, 0x84  # libsumo ids
_HISTORY_S = 10.0  # front-bumper history recorded before a window (to place the centre)


@dataclass
class SynthConfig:
    """Everything that determines a synthetic dataset (CLI flags; ``None`` = preset value)."""

    preset: str = "tiny"
    out: Path = Path("synth_out")
    seed: int = 0
    net: Path | None = None
    routes: Path | None = None
    days: int | None = None
    periods_per_day: int | None = None
    period_minutes: float | None = None
    frame_dt: float | None = None
    test_days: int = 1
    warmup_s: float | None = None
    step_length: float | None = None
    veh_per_hour: float | None = None
    lateral_resolution: float | None = None
    noise_sigma_m: float | None = None
    quiet: bool = False
    overwrite: bool = False
    extra: dict = field(default_factory=dict)

    def resolved(self) -> dict:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r} (choose from {sorted(PRESETS)})")
        p = PRESETS[self.preset]
        r = p.to_dict()
        for k in ("days", "periods_per_day", "period_minutes", "frame_dt", "warmup_s",
                  "step_length", "veh_per_hour", "lateral_resolution", "noise_sigma_m"):
            v = getattr(self, k)
            if v is not None:
                r[k] = v
        return r


def _validate(r: dict, cfg: SynthConfig) -> None:
    if r["days"] < 1 or r["periods_per_day"] < 1:
        raise ValueError("--days and --periods-per-day must be >= 1")
    if not 0 <= cfg.test_days < r["days"]:
        raise ValueError(f"--test-days {cfg.test_days} must be in [0, days) (days={r['days']})")
    pm = float(r["period_minutes"])
    if pm <= 0 or abs(pm - round(pm)) > 1e-9:
        raise ValueError(f"--period-minutes must be a positive whole number (got {pm}): "
                         "file names carry HHMM start and end times")
    if DAY_START_MIN + r["periods_per_day"] * pm >= 24 * 60:
        raise ValueError("the periods of a day must end before midnight")
    st, fd = float(r["step_length"]), float(r["frame_dt"])
    if st <= 0 or fd <= 0:
        raise ValueError("--step-length and --frame-dt must be positive")
    if abs(pm * 60 / st - round(pm * 60 / st)) > 1e-6 or \
            abs(r["warmup_s"] / st - round(r["warmup_s"] / st)) > 1e-6:
        raise ValueError("period and warm-up must be whole multiples of the step length")


OUTPUT_ENTRIES = ("raw", "ground_truth", "sumo", "network.net.xml", "manifest.json")
"""What a run writes into ``out``: the only entries ``overwrite=True`` ever removes."""


def prepare_output_dir(out: Path, overwrite: bool, inputs: dict[str, Path | None]) -> None:
    """Make ``out`` ready for a run without losing anything the user did not ask to lose.

    A missing or empty folder is used as is. A non-empty one is refused unless ``overwrite``;
    then only the generator's own entries (:data:`OUTPUT_ENTRIES`) are removed, other files
    stay, and an input (``inputs``: flag -> path) lying inside one of them is an error
    instead of being deleted before it is read.

    Raises:
        FileExistsError: ``out`` is a file, or a non-empty folder and not ``overwrite``.
        ValueError: with ``overwrite``, an input lies inside an entry that would be replaced.
    """
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: exists and is not a folder")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if not entries:
        out.mkdir(parents=True, exist_ok=True)
        return
    if not overwrite:
        shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        raise FileExistsError(
            f"--out {out}: folder is not empty ({shown}); choose an empty or new folder, or "
            "pass --overwrite to replace an earlier run's raw/, ground_truth/, sumo/, "
            "network.net.xml and manifest.json there")
    owned = [(out / name).resolve() for name in OUTPUT_ENTRIES]
    for flag, path in inputs.items():
        if path is None:
            continue
        src = path.resolve()
        for o in owned:
            if src == o or o in src.parents:
                raise ValueError(f"{flag} {path}: lies inside {o}, which --overwrite replaces; "
                                 "move it out of the output folder first")
    for name in OUTPUT_ENTRIES:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def generate(preset: str = "tiny", out: str | Path = "synth_out", seed: int = 0,
             **overrides) -> Path:
    """Generate a synthetic pNEUMA dataset; returns ``out`` (see the module docstring).

    Keyword overrides are the :class:`SynthConfig` fields (``net``, ``routes``, ``days``,
    ``periods_per_day``, ``period_minutes``, ``frame_dt``, ``test_days``, ``warmup_s``,
    ``step_length``, ``veh_per_hour``, ``lateral_resolution``, ``noise_sigma_m``, ``quiet``,
    ``overwrite``). A non-empty ``out`` is refused unless ``overwrite=True`` (see
    :func:`prepare_output_dir`): a dataset is never deleted by accident.
    """
    for k in ("net", "routes"):
        if overrides.get(k) is not None:
            overrides[k] = Path(overrides[k])
    cfg = SynthConfig(preset=preset, out=Path(out), seed=int(seed), **overrides)
    return run_synth(cfg)


def _log(cfg: SynthConfig, msg: str) -> None:
    if not cfg.quiet:
        print(msg, flush=True)


def run_synth(cfg: SynthConfig) -> Path:
    import importlib.metadata as md

    import lasil_pyg

    r = cfg.resolved()
    _validate(r, cfg)
    # inputs are checked before the output folder is touched
    if cfg.net is not None and not cfg.net.is_file():
        raise FileNotFoundError(f"--net: no such file: {cfg.net}")
    if cfg.routes is not None and not cfg.routes.is_file():
        raise FileNotFoundError(f"--routes: no such file: {cfg.routes}")
    out = cfg.out
    prepare_output_dir(out, cfg.overwrite,
                       {"--net": cfg.net, "--routes": cfg.routes})
    for sub in ("raw", "ground_truth", "sumo"):
        (out / sub).mkdir(parents=True)
    net_file = out / "network.net.xml"
    t0 = _time.perf_counter()
    with tempfile.TemporaryDirectory() as td:
        if cfg.net is not None:
            geo = install_net(cfg.net, net_file)
        elif r["grid"] is not None:
            from lasil_pyg.synth.presets import GridSpec

            geo = build_grid_town(GridSpec(**r["grid"]), net_file, cfg.seed, Path(td))
        else:
            raise ValueError(f"preset {cfg.preset!r} needs --net")
    rng = np.random.default_rng([cfg.seed, 1])
    pool = drivers.sample_population(rng, int(r["types_per_class"]), float(r["step_length"]),
                                     speed_scale=float(r["speed_scale"]))
    vtypes = drivers.write_vtypes(out / "sumo" / "vtypes.add.xml", pool)
    model_of = {a["id"]: a["carFollowModel"] for a in pool}

    step = float(r["step_length"])
    period_s = float(r["period_minutes"]) * 60.0
    warm = float(r["warmup_s"])
    n_per = int(r["periods_per_day"])
    total_s = warm + n_per * period_s
    periods = []
    for day in range(1, int(r["days"]) + 1):
        if cfg.routes is not None:
            routes = out / "sumo" / "routes.rou.xml"
            if day == 1:  # the same demand every day (each day has its own SUMO seed)
                demand = prepare_routes(cfg.routes, routes, float(r["demand_share"]),
                                        np.random.default_rng([cfg.seed, 4]),
                                        r["demand_max_per_hour"])
                departures = read_departures(routes)
        else:
            routes = out / "sumo" / f"trips_day{day}.rou.xml"
            demand = write_trips(routes, net_file, np.random.default_rng([cfg.seed, 2, day]),
                                 total_s, float(r["veh_per_hour"]), r["type_mix"],
                                 float(r["fringe_share"]))
            departures = None
        windows = [(warm + p * period_s, warm + (p + 1) * period_s) for p in range(n_per)]
        td0 = _time.perf_counter()
        rec = _run_day(net_file, routes, vtypes, step, total_s, windows,
                       float(r["lateral_resolution"]), sumo_seed=cfg.seed * 1000 + day,
                       departures=departures)
        _log(cfg, f"day {day}: SUMO {total_s:.0f} s simulated in "
                  f"{_time.perf_counter() - td0:.1f} s, {len(rec['names'])} vehicles inserted")
        for p, (ws, we) in enumerate(windows):
            d = BASE_DATE + timedelta(days=day - 1)
            m0 = DAY_START_MIN + int(round(p * period_s / 60))
            m1 = DAY_START_MIN + int(round((p + 1) * period_s / 60))
            name = pneuma_filename(d.strftime("%Y%m%d"), 1, f"{m0 // 60:02d}{m0 % 60:02d}",
                                   f"{m1 // 60:02d}{m1 % 60:02d}")
            prng = np.random.default_rng([cfg.seed, 3, day, p])
            tracks, gt, dropped = _period_tracks(rec, p, ws, we, step, float(r["frame_dt"]),
                                                 geo, prng, float(r["noise_sigma_m"]),
                                                 float(r["noise_tau_s"]))
            for g in gt.values():  # the driver model of every track (population ground truth)
                g["car_follow_model"] = model_of.get(g["sumo_type"], "")
            path = write_pneuma_csv(out / "raw" / name, tracks)
            stem = name[:-4]
            gt_doc = {"file": name, "sumo_time_at_file_start": ws, "duration_s": period_s,
                      "frame_dt": float(r["frame_dt"]), "tracks": gt}
            (out / "ground_truth" / f"{stem}.routes.json").write_text(
                json.dumps(gt_doc, separators=(",", ":")) + "\n")
            counts = dict(rec["counts"][p])
            counts["short_tracks_dropped"] = dropped
            periods.append({
                "file": name, "day": day, "period": p + 1,
                "split": "test" if day > int(r["days"]) - cfg.test_days else "train",
                "sumo_time_at_file_start": ws, "duration_s": period_s,
                "n_tracks": len(tracks), "n_points": tracks.n_points,
                "bytes": path.stat().st_size,
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "type_counts": {t: int((tracks.vtype == i).sum())
                                for i, t in enumerate(VEHICLE_TYPES)},
                "sumo": counts, "demand": demand,
            })
            _log(cfg, f"  {name}: {len(tracks)} tracks, {tracks.n_points} frames, "
                      f"{path.stat().st_size / 1e6:.1f} MB; SUMO {counts}")
    res = {k: v for k, v in r.items() if k != "name"}
    manifest = {
        "format": "lasil-pyg synthetic pNEUMA", "version": 1,
        "preset": cfg.preset, "seed": cfg.seed,
        "days": int(r["days"]), "periods_per_day": n_per, "test_days": cfg.test_days,
        "settings": res,
        "net": {"file": net_file.name, "source": cfg.net.name if cfg.net else "netgenerate",
                "location": geo.location_attributes()},
        "routes": cfg.routes.name if cfg.routes else None,
        "periods": periods,
        "total_bytes": int(sum(p["bytes"] for p in periods)),
        "versions": {"sumo": md.version("eclipse-sumo"), "lasil_pyg": lasil_pyg.__version__},
        "population": {"spec": drivers.population_spec(step),
                       "model_counts": drivers.model_counts(pool), "pool": pool},
        "noise": {"model": "AR(1) per axis on positions", "sigma_m": r["noise_sigma_m"],
                  "tau_s": r["noise_tau_s"]},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    _log(cfg, f"synth: {len(periods)} files, {manifest['total_bytes'] / 1e6:.1f} MB in "
              f"{_time.perf_counter() - t0:.1f} s -> {out}")
    return out


RETRY_AFTER_S = 1.0
"""A vehicle of given demand still waiting this long at its recorded entry is moved back."""
RETRY_BACK_M = 10.0
"""First move back along an edge; every further retry on that edge doubles it (down to 0 m)."""
UPSTREAM_MAX_M = 400.0
"""How far upstream of its recorded entry (along edges prepended to its route) a blocked
vehicle may be re-inserted at most; beyond that it waits at the start of the farthest one."""


GIVEN_DEMAND_OPTIONS = ["--ignore-junction-blocker", "10", "--time-to-impatience", "30",
                        "--lanechange.overtake-right", "true"]
"""Extra SUMO options of runs on given (recorded) demand: real downtown demand is denser than
SUMO's junctions pass with the defaults, and the backlog of vehicles waiting to enter grows
(Athens routes15, 5 min: never inserted 10.8 % -> 8.6 % of the vehicles due, no teleports).
A vehicle blocking a junction for 10 s is ignored by the others, waiting drivers accept
smaller gaps after 30 s (not 180 s), and passing on the right is allowed (as in Athens)."""


class _Upstream:
    """Edges leading into an edge (for a vehicle class), from libsumo's lane links; cached.

    ``feeders(edge, vclass)`` lists the non-internal edges with a lane whose link reaches a
    lane of ``edge`` that ``vclass`` may use, each as ``(edge id, length m)``.
    """

    def __init__(self, ls):
        self.ls = ls
        self._into: dict[str, list[tuple[str, str, str]]] | None = None
        self._cache: dict[tuple[str, str], list[tuple[str, float]]] = {}

    def _allows(self, lane: str, vclass: str) -> bool:
        ls = self.ls
        allowed = ls.lane.getAllowed(lane)
        return (not allowed or vclass in allowed) and vclass not in ls.lane.getDisallowed(lane)

    def feeders(self, edge: str, vclass: str) -> list[tuple[str, float]]:
        key = (edge, vclass)
        if key not in self._cache:
            ls = self.ls
            if self._into is None:  # one pass over all lanes: target edge -> (from lane, to lane)
                self._into = {}
                for lane in ls.lane.getIDList():
                    src = ls.lane.getEdgeID(lane)
                    if src.startswith(":"):
                        continue
                    for link in ls.lane.getLinks(lane):
                        dst = link[0]
                        self._into.setdefault(ls.lane.getEdgeID(dst), []).append(
                            (src, lane, dst))
            out: dict[str, float] = {}
            for src, lane, dst in self._into.get(edge, ()):
                if src != edge and self._allows(lane, vclass) and self._allows(dst, vclass):
                    out[src] = ls.lane.getLength(lane)
            self._cache[key] = sorted(out.items())
        return self._cache[key]


def _free_length(ls, edge: str) -> float:
    """Lane metres of ``edge`` not occupied by vehicles (a crude measure of room to enter)."""
    n = ls.edge.getLaneNumber(edge)
    length = ls.lane.getLength(f"{edge}_0")
    used = sum(ls.vehicle.getLength(v) + ls.vehicle.getMinGap(v)
               for v in ls.edge.getLastStepVehicleIDs(edge))
    return n * length - used


def _retry_insertions(ls, now: float, departures: dict, retry: dict,
                      upstream: _Upstream | None = None) -> None:
    """Re-insert vehicles that cannot enter at their recorded ``departPos`` further upstream.

    A vehicle waiting for insertion (SUMO's pending list) for :data:`RETRY_AFTER_S` is taken
    out of the insertion queue and added again, same id, drawn vType, lane choice
    (``best``), speed and arrival:

    1. on its recorded first edge at ``departPos - RETRY_BACK_M * 2^(n-1)`` (n-th retry, at
       least 0 m): behind the queue that occupies its recorded entry point;
    2. once at 0 m (and ``upstream`` is given), on an edge leading into its current first
       edge, prepended to its route: of the feeders its class may use, the one with the
       most free lane length (so a blocked entry spreads over its neighbouring approaches),
       :data:`RETRY_BACK_M` before that edge's end, then moving back along it as in 1; and
       so on to the next edge upstream, until :data:`UPSTREAM_MAX_M` from the recorded
       entry or an edge without feeders (the network's fringe), where it waits (insertion
       only delayed).

    ``retry``: id -> ``[retries on the current edge, last try time, departPos, metres of
    prepended edges, prepended edges]``; the vehicle entered ``recorded departPos +
    prepended metres - departPos`` upstream of its recorded entry.
    """
    for vid in ls.simulation.getPendingVehicles():
        st = retry.get(vid)
        if st is None:
            if vid in departures:
                retry[vid] = [0, now, departures[vid][1], 0.0, 0]
            continue
        if now - st[1] < RETRY_AFTER_S - 1e-9:
            continue
        route = list(ls.vehicle.getRoute(vid))
        if st[2] > 0.0:
            st[0] += 1
            base = departures[vid][1] if st[4] == 0 else ls.lane.getLength(f"{route[0]}_0")
            st[2] = max(0.0, base - RETRY_BACK_M * 2.0 ** (st[0] - 1))
        else:
            if upstream is None or st[3] + departures[vid][1] >= UPSTREAM_MAX_M:
                continue
            vclass = ls.vehicletype.getVehicleClass(ls.vehicle.getTypeID(vid))
            cands = [c for c in upstream.feeders(route[0], vclass) if c[0] not in route]
            if not cands:
                continue
            up, length = max(cands, key=lambda c: (_free_length(ls, c[0]), c[0]))
            route.insert(0, up)
            st[0], st[3], st[4] = 1, st[3] + length, st[4] + 1
            st[2] = max(0.0, length - RETRY_BACK_M)  # behind the end of the feeder
        st[1] = now
        _, _, dspeed, apos = departures[vid]
        rid = f"__lasil_retry__{vid}__{st[4]}_{st[0]}"
        ls.route.add(rid, route)
        vtype = ls.vehicle.getTypeID(vid)
        ls.vehicle.remove(vid)
        ls.vehicle.add(vid, rid, typeID=vtype, depart="now", departLane="best",
                       departPos=f"{st[2]:.2f}", departSpeed=dspeed or "max",
                       arrivalPos=apos or "max")


def _run_day(net: Path, routes: Path, vtypes: Path, step: float, total_s: float,
             windows: list[tuple[float, float]], lateral_resolution: float,
             sumo_seed: int, departures: dict | None = None) -> dict:
    """One SUMO run; per-step samples of every vehicle during the windows + counts.

    ``departures`` (:func:`lasil_pyg.synth.demand.read_departures` of ``routes``) turns on
    the re-insertion of blocked vehicles (:func:`_retry_insertions`); the returned
    ``depart_delay`` / ``moved_back_m`` (per inserted vehicle, NaN when not listed) say
    how late and how far upstream of its recorded entry each one entered.
    """
    import libsumo as ls
    import sumolib

    n_steps = int(round(total_s / step))
    wk = [(int(round(a / step)), int(round(b / step))) for a, b in windows]
    rec_from = max(1, wk[0][0] - int(round(_HISTORY_S / step)))
    rec_to = wk[-1][1]
    cmd = [sumolib.checkBinary("sumo"), "-n", str(net), "-r", str(routes),
           "-a", str(vtypes), "--step-length", f"{step:g}", "--begin", "0",
           "--end", f"{total_s:g}", "--seed", str(int(sumo_seed)),
           "--lateral-resolution", f"{lateral_resolution:g}",
           "--collision.action", "warn", "--collision.mingap-factor", "0",
           # try every pending vehicle of an edge each step: one blocked departPos must not
           # hold back the later vehicles entering the same edge elsewhere or on another lane
           "--eager-insert", "true",
           "--time-to-teleport", "300", "--ignore-route-errors", "true",
           "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
           "--xml-validation", "never", "--device.rerouting.probability", "0"]
    if departures:
        cmd += GIVEN_DEMAND_OPTIONS
    ls.start(cmd)
    names: list[str] = []
    types: list[str] = []
    index: dict[str, int] = {}
    roads: dict[str, int] = {}
    chunks: list[tuple] = []
    counts = []
    cum = {"inserted": 0, "arrived": 0, "teleports": 0}
    coll_pairs: set[tuple[str, str]] = set()
    coll_vehicles: set[str] = set()
    snap = None
    present = []
    retry: dict[str, list] = {}
    delay: list[float] = []
    moved: list[float] = []
    upstream_edges: list[int] = []
    upstream = _Upstream(ls)
    cum["moved_back"] = 0
    try:
        variables = (_POS, _ANGLE, _SPEED, _ACC, _ROAD, _DIST)
        for k in range(1, n_steps + 1):
            ls.simulationStep()
            for vid in ls.simulation.getDepartedIDList():
                index[vid] = len(names)
                names.append(vid)
                types.append(ls.vehicle.getTypeID(vid))
                ls.vehicle.subscribe(vid, variables)
                rec_entry = departures.get(vid) if departures else None
                if rec_entry is None:
                    delay.append(np.nan)
                    moved.append(np.nan)
                    upstream_edges.append(0)
                else:
                    delay.append(ls.vehicle.getDeparture(vid) - rec_entry[0])
                    st = retry.pop(vid, None)
                    moved.append(rec_entry[1] + st[3] - st[2] if st is not None else 0.0)
                    upstream_edges.append(st[4] if st is not None else 0)
                    cum["moved_back"] += moved[-1] > 0
            if departures:
                _retry_insertions(ls, k * step, departures, retry, upstream)
            cum["inserted"] += ls.simulation.getDepartedNumber()
            cum["arrived"] += ls.simulation.getArrivedNumber()
            cum["teleports"] += ls.simulation.getStartingTeleportNumber()
            for c in ls.simulation.getCollisions():
                coll_pairs.add((c.collider, c.victim))
                coll_vehicles.update((c.collider, c.victim))
            if rec_from <= k <= rec_to:
                res = ls.vehicle.getAllSubscriptionResults()
                vals = list(res.values())
                chunks.append((
                    np.fromiter((index[v] for v in res), np.int32, len(vals)),
                    np.full(len(vals), k, np.int64),
                    np.array([d[_POS] for d in vals], np.float64).reshape(-1, 2),
                    np.array([d[_ANGLE] for d in vals], np.float64),
                    np.array([d[_SPEED] for d in vals], np.float64),
                    np.array([d[_ACC] for d in vals], np.float64),
                    np.array([roads.setdefault(d[_ROAD], len(roads)) for d in vals], np.int32),
                    np.array([d[_DIST] for d in vals], np.float64),
                ))
                present.append(len(vals))
            # a window's last step closes it before the next window (same step) opens
            for _, b in wk:
                if k == b and snap is not None:
                    c0, cp0, cv0 = snap
                    counts.append({
                        "inserted": cum["inserted"] - c0["inserted"],
                        "arrived": cum["arrived"] - c0["arrived"],
                        "teleports": cum["teleports"] - c0["teleports"],
                        "moved_back": cum["moved_back"] - c0["moved_back"],
                        "collisions": len(coll_pairs) - cp0,
                        "vehicles_in_collisions": len(coll_vehicles) - cv0,
                        "pending_at_end": len(ls.simulation.getPendingVehicles()),
                        "mean_vehicles": round(float(np.mean(present)), 2) if present else 0.0,
                        "max_vehicles": int(max(present)) if present else 0,
                        "inserted_so_far": cum["inserted"],
                    })
            for a, _ in wk:
                if k == a:
                    snap = (dict(cum), len(coll_pairs), len(coll_vehicles))
                    present = [present[-1]] if present else []
    finally:
        ls.close()
    cat = [np.concatenate(x) if chunks else np.empty(0) for x in zip(*chunks)]
    if not chunks:
        cat = [np.empty(0, np.int32), np.empty(0, np.int64), np.empty((0, 2)), np.empty(0),
               np.empty(0), np.empty(0), np.empty(0, np.int32), np.empty(0)]
    # libsumo reports INVALID_DOUBLE_VALUE (-2^30) positions for vehicles that are off the
    # net (mid-teleport); drop those rows, which splits the track like a teleport should
    ok = (np.abs(cat[2]) < 1e7).all(axis=1) if len(cat[2]) else np.ones(0, dtype=bool)
    veh, ks, pos, ang, spd, acc, road, dist = (x[ok] for x in cat)
    type_class = np.array([drivers.class_of_sumo_type(t) for t in types], dtype=np.int8)
    road_names = [None] * len(roads)
    for nme, c in roads.items():
        road_names[c] = nme
    internal = np.array([n.startswith(":") for n in road_names], dtype=bool)
    return {"names": names, "types": types, "type_class": type_class, "veh": veh, "k": ks,
            "pos": pos, "angle": ang, "speed": spd, "acc": acc, "road": road, "dist": dist,
            "road_names": road_names, "internal": internal, "windows_k": wk,
            "counts": counts, "depart_delay": np.array(delay, np.float64),
            "moved_back_m": np.array(moved, np.float64),
            "upstream_edges": np.array(upstream_edges, np.int32)}


def _ar1_noise(rng: np.random.Generator, track: np.ndarray, first: np.ndarray,
               n: int, sigma: float, phi: float) -> np.ndarray:
    """[n, 2] stationary AR(1) noise, restarted at every track start (vectorised).

    Filters the concatenation of all tracks once, then removes what leaked across track
    boundaries: ``y[s+j] -= phi^(j+1) * y[s-1]`` for a track starting at ``s``.
    """
    from scipy.signal import lfilter

    if n == 0:
        return np.zeros((0, 2))
    u = rng.normal(0.0, sigma * np.sqrt(1 - phi * phi), (n, 2))
    u[first] = rng.normal(0.0, sigma, (int(first.sum()), 2))  # stationary start
    y = lfilter([1.0], [1.0, -phi], u, axis=0)
    starts = np.flatnonzero(first)
    start_of = starts[np.searchsorted(starts, np.arange(n), side="right") - 1]
    j = np.arange(n) - start_of
    prev = np.where(start_of > 0, start_of - 1, 0)
    leak = np.where((start_of > 0)[:, None], y[prev], 0.0) * (phi ** (j + 1))[:, None]
    return y - leak


def _centres(veh: np.ndarray, k: np.ndarray, front: np.ndarray, ang: np.ndarray,
             dist: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle centres from SUMO's front-bumper samples (sorted by vehicle, then step).

    The centre is where the front bumper was when the odometer read ``dist - half`` (so it
    stays on the driven path through turns, unlike ``front - half * heading``); before the
    first sample of a run it is extrapolated straight back along the heading.
    """
    n = len(k)
    if n == 0:
        return np.empty(0), np.empty(0)
    new = np.ones(n, dtype=bool)
    new[1:] = (veh[1:] != veh[:-1]) | (k[1:] != k[:-1] + 1)
    seg = np.cumsum(new) - 1
    start = np.flatnonzero(new)
    end = np.concatenate([start[1:], [n]]) - 1
    d = dist  # SUMO's odometer: non-decreasing along a vehicle's run
    span = float(np.max(dist) - np.min(dist)) + 1e3
    key = seg * span + (d - d[start][seg])
    target = d - half
    tkey = seg * span + (target - d[start][seg])
    j = np.searchsorted(key, tkey, side="right") - 1
    s0, s1 = start[seg], end[seg]
    before = target < d[s0]
    j = np.clip(j, s0, np.maximum(s1 - 1, s0))
    j1 = np.minimum(j + 1, s1)
    dd = d[j1] - d[j]
    w = np.clip(np.where(dd > 0, (target - d[j]) / np.where(dd > 0, dd, 1.0), 0.0), 0.0, 1.0)
    x = front[j, 0] * (1 - w) + front[j1, 0] * w
    y = front[j, 1] * (1 - w) + front[j1, 1] * w
    back = d[s0] - target  # distance to extrapolate behind the first sample
    x = np.where(before, front[s0, 0] - np.sin(ang[s0]) * back, x)
    y = np.where(before, front[s0, 1] - np.cos(ang[s0]) * back, y)
    return x, y


def _period_tracks(rec: dict, p: int, ws: float, we: float, step: float, frame_dt: float,
                   geo, rng: np.random.Generator, sigma: float, tau_s: float):
    """Samples of window ``p`` -> (PneumaTracks, ground-truth dict, tracks dropped)."""
    from lasil_pyg.data.pneuma import resample_tracks
    from lasil_pyg.features import VEHICLE_LENGTH_M

    a, b = rec["windows_k"][p]
    hist = int(round(_HISTORY_S / step))
    sel = np.flatnonzero((rec["k"] >= a - hist) & (rec["k"] <= b))
    veh, k = rec["veh"][sel], rec["k"][sel]
    order = np.lexsort((k, veh))
    sel, veh, k = sel[order], veh[order], k[order]
    cx, cy = _centres(veh, k, rec["pos"][sel], np.radians(rec["angle"][sel]),
                      rec["dist"][sel], np.asarray(VEHICLE_LENGTH_M)[rec["type_class"][veh]] / 2)
    inwin = k >= a
    sel, veh, k, cx, cy = sel[inwin], veh[inwin], k[inwin], cx[inwin], cy[inwin]
    n = len(sel)
    # one track per contiguous run of steps of one vehicle (a teleport splits it)
    new = np.ones(n, dtype=bool)
    if n > 1:
        new[1:] = (veh[1:] != veh[:-1]) | (k[1:] != k[:-1] + 1)
    seg = np.cumsum(new) - 1
    n_seg = int(seg[-1]) + 1 if n else 0
    seg_off = np.concatenate([np.flatnonzero(new), [n]]).astype(np.int64)
    ang = np.radians(rec["angle"][sel])
    x, y = cx, cy
    theta = np.unwrap(np.pi / 2 - ang)  # math heading; jumps between tracks are harmless
    t = (k - a) * step
    vals = np.stack([x, y, rec["speed"][sel], rec["acc"][sel], theta], axis=1)
    out_off, fsteps, fv = resample_tracks(seg_off, t, vals, frame_dt)
    ftrack = np.repeat(np.arange(n_seg), np.diff(out_off))
    n_frames_period = int(round((we - ws) / frame_dt))
    keep = fsteps < n_frames_period  # the frame at the window end belongs to the next file
    fsteps, fv, ftrack = fsteps[keep], fv[keep], ftrack[keep]
    cnt = np.bincount(ftrack, minlength=n_seg)
    live = cnt > 0
    dropped = int((~live).sum())
    # track order: first appearance, then SUMO insertion order (like pNEUMA ids)
    first_step = np.full(n_seg, np.iinfo(np.int64).max)
    np.minimum.at(first_step, ftrack, fsteps)
    seg_veh = veh[seg_off[:-1]] if n_seg else np.empty(0, np.int32)
    seg_order = np.lexsort((seg_veh, first_step))
    seg_order = seg_order[live[seg_order]]
    rank = np.full(n_seg, -1)
    rank[seg_order] = np.arange(len(seg_order))
    pt_order = np.lexsort((fsteps, rank[ftrack]))
    fsteps, fv, ftrack = fsteps[pt_order], fv[pt_order], ftrack[pt_order]
    newt = rank[ftrack]
    n_tr = len(seg_order)
    offsets = np.zeros(n_tr + 1, dtype=np.int64)
    np.cumsum(np.bincount(newt, minlength=n_tr), out=offsets[1:])
    P = len(fsteps)
    fx, fy, fspeed, facc, fth = fv.T if P else (np.empty(0),) * 5
    same_prev = np.zeros(P, dtype=bool)
    same_prev[1:] = newt[1:] == newt[:-1]
    same_next = np.zeros(P, dtype=bool)
    same_next[:-1] = same_prev[1:]
    fwd = np.zeros(P)
    fwd[:-1] = np.diff(fth) / frame_dt
    bwd = np.zeros(P)
    bwd[1:] = fwd[:-1]
    nv = same_next.astype(float) + same_prev.astype(float)
    rate = (np.where(same_next, fwd, 0.0) + np.where(same_prev, bwd, 0.0)) / np.maximum(nv, 1)
    lat_acc = fspeed * rate
    # clean path length per track; noisy positions are what a drone would measure
    step_len = np.zeros(P)
    if P > 1:
        step_len[1:] = np.hypot(np.diff(fx), np.diff(fy)) * same_prev[1:]
    traveled = np.bincount(newt, weights=step_len, minlength=n_tr)
    avg_speed = np.bincount(newt, weights=fspeed, minlength=n_tr) / np.maximum(
        np.diff(offsets), 1) * 3.6
    phi = float(np.exp(-frame_dt / tau_s)) if tau_s > 0 else 0.0
    noise = _ar1_noise(rng, newt, ~same_prev, P, sigma, phi)
    # Real drone tracks of a standing vehicle stay put (the tracker holds the box); noise of
    # full amplitude made stopped vehicles look like moving at ~0.5 m/s (stopped share 0.14
    # instead of the SUMO truth's 0.25-0.28 on the town). Fade it out below 1 m/s.
    noise = noise * np.clip(np.maximum(fspeed, 0.0) / 1.0, 0.0, 1.0)[:, None]
    lon, lat = geo.xy_to_lonlat(fx + noise[:, 0], fy + noise[:, 1])
    seg_ids = seg_order
    tracks = PneumaTracks(
        track_id=np.arange(1, n_tr + 1), vtype=rec["type_class"][seg_veh[seg_ids]],
        traveled_d=traveled, avg_speed=avg_speed, offsets=offsets,
        lat=np.asarray(lat), lon=np.asarray(lon), speed=np.maximum(fspeed, 0.0) * 3.6,
        lon_acc=facc, lat_acc=lat_acc, time=np.round(fsteps * frame_dt, 6),
    )
    # ground truth: edges driven in the window (consecutive duplicates and internal removed)
    road = rec["road"][sel]
    change = np.ones(n, dtype=bool)
    if n > 1:
        change[1:] = (road[1:] != road[:-1]) | new[1:]
    take = change & ~rec["internal"][road] if n else change
    gt = {}
    names, types, rn = rec["names"], rec["types"], rec["road_names"]
    take_idx = np.flatnonzero(take)
    take_seg = seg[take_idx]
    bounds = np.searchsorted(take_seg, np.arange(n_seg + 1))
    for tid, s in enumerate(seg_ids, start=1):
        v = int(seg_veh[s])
        edges = [rn[c] for c in road[take_idx[bounds[s]:bounds[s + 1]]]]
        gt[str(tid)] = {"sumo_id": names[v], "type": VEHICLE_TYPES[int(rec["type_class"][v])],
                        "sumo_type": types[v], "edges": edges}
        dl = rec["depart_delay"][v] if len(rec.get("depart_delay", ())) else np.nan
        if np.isfinite(dl):  # given demand: how late / how far upstream it really entered
            gt[str(tid)]["depart_delay_s"] = round(float(dl), 2)
            gt[str(tid)]["moved_back_m"] = round(float(rec["moved_back_m"][v]), 2)
            gt[str(tid)]["upstream_edges"] = int(rec["upstream_edges"][v])
    return tracks, gt, dropped


def _asdict(cfg: SynthConfig) -> dict:
    d = asdict(cfg)
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
