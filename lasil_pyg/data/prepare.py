"""``lasil-pyg prepare``: raw pNEUMA CSVs -> the prepared cache (:mod:`lasil_pyg.data.cache`).

Per raw file (one recording period, ``period_id`` = file stem)::

    read_pneuma_csv -> lon/lat -> network x/y -> bad-record rules -> resample to 0.4 s
    -> map matching (batched HMM) -> route polylines, edge/prog per point -> lights -> save

Rules for bad records (every drop is counted in the manifest's ``dropped``, never silent):

``bad_line:<reason>``  a malformed raw line (NaN, wrong field count, ...; the reader's
                       reasons). ``--strict`` raises ``FILE:LINE: ...`` instead.
``pedestrian``/``bicycle``  non-motorised road users (skipped by the reader).
``jump``               a raw step faster than ``max_speed`` (40 m/s): the track is cut there
                       and only its longest jump-free piece is kept (counted once per track;
                       ``jump_points`` counts the points cut away).
``too_short``          fewer than ``min_steps`` (5, i.e. 2 s) grid steps, before or after
                       trimming.
``off_network``        no road within the matcher's search radius, or median distance to the
                       matched lanes above ``off_network_dist`` (10 m).
``trimmed_points``     steps at the start/end of a track farther than ``trim_dist`` (15 m)
                       from its route (track beyond the network border) are cut away.
``route_error``        the matched route could not be turned into a polyline.
``speed_capped``       recorded speeds above ``max_speed`` (counted in points) are capped to it
                       (the jump rule already keeps no position step faster than that).

A file whose share of ``off_network`` tracks (of those long enough to be matched) exceeds
``max_off_network`` (0.5, ``--max-off-network``) is an error, not a nearly empty period: the
network does not cover the recording (the wrong ``--net``, or lat/lon swapped), and the
message says so. Raw files must be named like pNEUMA recordings
(``YYYYMMDD_dN_HHMM_HHMM.csv``): the name gives the day (split) and the period; any other
name is refused before anything is prepared, as is a ``--test-days`` that leaves no
training day.

Positions are resampled linearly onto the period's global grid ``t = k * 0.4`` (period time);
speeds are the recorded speeds (km/h -> m/s) resampled the same way. ``prog`` starts at the
nearest route point within ``prog_window`` points of the matcher's position along the route
at a track's first point, then follows the simulator's progress rule
(:meth:`lasil_pyg.scene.gathers.RouteArrays.advance`: nearest route point ahead, within the
distance driven) point by point, so a replay of the log has exactly the cache's progress.
The destination is the last kept point.

Resumability: each period is written to ``periods/.<id>.tmp-<pid>`` and renamed to
``periods/<id>`` only when complete; a period counts as done iff ``periods/<id>/meta.json``
exists, so a killed run continues where it stopped and a half-written period is never used
(stale temporary directories are removed on start).

Resume is keyed on content, not names: every period's ``summary.json`` records its
``inputs`` (:func:`period_inputs`): the full-content SHA-256 and size of the raw file and of
the network file, the ground-truth routes file when there is one, and every option that
changes the period's arrays (``lights_from_net``, the light ``time_shift``, the
:class:`PrepareRules`, the matcher options, the cache format). A done period whose inputs
differ from this run's (or that has no record) is refused with a one-line message naming
the period and what differs; ``overwrite=True`` (``--overwrite``) redoes such periods
instead. Hashing reads every input once per run (measured ~0.7 GB/s on a loaded 2-core
machine). The network copy in the cache is compared by SHA-256 too, and ``--out`` must be a
new or empty folder or an earlier cache: a folder with another ``manifest.json`` (e.g. the
one ``lasil-pyg synth`` writes) is refused rather than overwritten.

Split: the last ``test_days`` recording days (file-name dates) are ``test``, the others
``train``; the first period (earliest start time) of the first day is ``excluded`` unless
``keep_first_period`` (as in the paper).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lasil_pyg import validation as V
from lasil_pyg.constants import STEP_DT
from lasil_pyg.data.cache import CACHE_FORMAT_VERSION, CacheManifest, PeriodData, PeriodInfo
from lasil_pyg.sim_config import SimConfig

FAULT_ENV = "LASIL_PYG_PREPARE_FAULT"
"""Fault injection for tests: a period id whose worker dies after writing its temp dir."""


@dataclass
class PrepareRules:
    """The explicit rules applied to every track (see the module docstring).

    ``prog_window``: the first point's route progress is searched within this many route
    points of the matcher's position along the route. ``progress_window``: the simulator's
    ``SimConfig.progress_window`` (the later points follow its progress rule).
    """

    max_speed: float = 40.0
    min_steps: int = 5
    off_network_dist: float = 10.0
    trim_dist: float = 15.0
    route_ds: float = 1.0
    prog_window: int = 8
    progress_window: int = field(default_factory=lambda: SimConfig().progress_window)
    match_batch: int = 512


@dataclass
class _Job:
    raw: str
    net: str
    out: str
    lights_from_net: bool
    time_shift: float | None
    strict: bool
    rules: PrepareRules
    matcher_kw: dict = field(default_factory=dict)
    truth_routes: str | None = None
    inputs: dict = field(default_factory=dict)  # period_inputs(), stored in summary.json
    max_off_network: float = 1.0  # refuse the file above this off-network share (not hashed)


# ----------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _worker_state(net_path: str, matcher_kw: dict):
    """Network and matcher, loaded once per process."""
    key = (net_path, tuple(sorted(matcher_kw.items())))
    if _WORKER.get("key") != key:
        from lasil_pyg.roads.matching import MapMatcher
        from lasil_pyg.roads.network import RoadNetwork

        net = RoadNetwork.load(net_path)
        _WORKER.update(key=key, net=net, matcher=MapMatcher(net, **matcher_kw))
    return _WORKER["net"], _WORKER["matcher"]


def _add(d: dict, key: str, n: int = 1) -> None:
    if n:
        d[key] = d.get(key, 0) + int(n)


def _longest_clean_run(step_ok: np.ndarray) -> tuple[int, int]:
    """Longest run of True in ``step_ok`` [n-1] (steps between points): point range [a, b)."""
    bad = np.flatnonzero(~step_ok)
    cuts = np.concatenate([[-1], bad, [len(step_ok)]])
    lens = np.diff(cuts)  # points per piece = lens
    k = int(np.argmax(lens))
    return int(cuts[k] + 1), int(cuts[k] + 1 + lens[k])


def _start_prog(route_xy: np.ndarray, route_edge: np.ndarray, route: list[int],
                pos: np.ndarray, occ: np.ndarray, to_end: np.ndarray, ds: float,
                window: int) -> int:
    """Route-point index of a track's first point, searched near the matcher's route position.

    A polyline run of an edge is its junction connector followed by the edge's shape, so the
    matcher's position is located by its distance ``to_end`` (m) to the end of the run;
    the nearest route point within ``window`` points of it is the start (the whole route when
    the runs do not match the route's edges). ``pos``, ``occ``, ``to_end``: [1] the first point.
    """
    m = len(route_xy)
    change = np.flatnonzero(np.concatenate([[True], route_edge[1:] != route_edge[:-1]]))
    run_edge = route_edge[change]
    if len(run_edge) == len(route) and np.array_equal(run_edge, np.asarray(route)):
        o = np.maximum(occ, 0)
        run_end = np.concatenate([change[1:], [m]]) - 1
        expect = np.clip(run_end[o] - np.clip(to_end, 0, None) / ds, change[o], run_end[o])
    else:  # fallback: nearest over the whole route
        expect = np.full(len(pos), m / 2.0)
        window = m
    base = np.clip(np.rint(expect).astype(np.int64) - window, 0, max(m - 1, 0))
    idx = np.minimum(base[:, None] + np.arange(2 * window + 1)[None, :], m - 1)
    diff = route_xy[idx] - pos[:, None, :]
    d = diff[..., 0] ** 2 + diff[..., 1] ** 2
    return int(idx[0, int(d[0].argmin())])


def _follow_routes(pos: np.ndarray, offset: np.ndarray, route_offset: np.ndarray,
                   route_xy: np.ndarray, route_width: np.ndarray, route_edge: np.ndarray,
                   prog0: np.ndarray, rules: PrepareRules) -> np.ndarray:
    """[P] int32 ``prog`` of every kept point: each track's start progress, then the
    simulator's progress rule (:meth:`lasil_pyg.scene.gathers.RouteArrays.follow`) over its
    stored (float32) positions, so a log replay's progress is the cache's exactly."""
    import torch

    from lasil_pyg.scene.gathers import RouteArrays, as_tensor

    if len(offset) == 0:
        return np.zeros(0, np.int32)
    ro = as_tensor(route_offset.astype(np.int64))
    routes = RouteArrays(as_tensor(route_xy), as_tensor(route_width),
                         as_tensor(route_edge.astype(np.int64)), ro[:-1], ro[1:] - ro[:-1])
    # The rule runs one small tensor step per 0.4 s of the longest track: intra-op threads
    # only spin on such steps (measured: 2 threads took prepare from 1.8 to 3.7 ms CPU per
    # track), so it runs on one; the caller's setting is restored.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode():
            prog = routes.follow(as_tensor(pos), torch.arange(len(offset)),
                                 as_tensor(offset.astype(np.int64)),
                                 as_tensor(prog0.astype(np.int64)), rules.route_ds,
                                 rules.progress_window)
    finally:
        torch.set_num_threads(threads)
    return prog.numpy().astype(np.int32)


def _edge_metrics(pred: list[list[int]], truth: list[list[int]]) -> tuple[int, int, int]:
    tp = fp = fn = 0
    for p, t in zip(pred, truth):
        a, b = set(p), set(t)
        tp += len(a & b)
        fp += len(a - b)
        fn += len(b - a)
    return tp, fp, fn


def process_file(job: _Job) -> dict:
    """Prepare one raw file into ``out/periods/<stem>``; returns its summary."""
    from lasil_pyg.data.pneuma import read_pneuma_csv, resample_tracks
    from lasil_pyg.roads.lights import (
        estimate_schedule,
        schedule_accuracy,
        schedule_from_network,
    )

    t_start = time.perf_counter()
    c_start = time.process_time()
    raw = Path(job.raw)
    pid = raw.stem
    rules = job.rules
    net, matcher = _worker_state(job.net, job.matcher_kw)
    geo = net.require_geo()
    dropped: dict[str, int] = {}
    tracks = read_pneuma_csv(raw, strict=job.strict)
    for reason, n in tracks.skipped.items():
        _add(dropped, reason if reason in ("pedestrian", "bicycle") else f"bad_line:{reason}", n)
    n_raw = len(tracks)
    x, y = geo.lonlat_to_xy(tracks.lon, tracks.lat)
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    t_max = float(tracks.time.max()) if tracks.n_points else 0.0
    n_total_steps = int(np.floor(t_max / STEP_DT + 1e-9)) + 1

    # rule "jump": keep the longest piece without a step faster than max_speed
    off = tracks.offsets
    keep_a = off[:-1].copy()
    keep_b = off[1:].copy()
    if tracks.n_points > 1:
        dt = np.diff(tracks.time)
        v = np.hypot(np.diff(x), np.diff(y)) / np.maximum(dt, 1e-6)
        tr = np.repeat(np.arange(n_raw), np.diff(off))
        jump = (tr[1:] == tr[:-1]) & (v > rules.max_speed)
        jumpy = np.unique(tr[:-1][jump])
        for i in jumpy:
            a, b = int(off[i]), int(off[i + 1])
            ra, rb = _longest_clean_run(~jump[a:b - 1])
            keep_a[i], keep_b[i] = a + ra, a + rb
        _add(dropped, "jump", len(jumpy))
        _add(dropped, "jump_points", int((keep_a - off[:-1]).sum() + (off[1:] - keep_b).sum()))
    lens = keep_b - keep_a
    new_off = np.concatenate([[0], np.cumsum(lens)])
    pidx = np.repeat(keep_a, lens) + np.arange(new_off[-1]) - np.repeat(new_off[:-1], lens)
    vals = np.stack([x[pidx], y[pidx], tracks.speed[pidx] / 3.6], axis=1)
    g_off, g_steps, g_vals = resample_tracks(new_off, tracks.time[pidx], vals, dt=STEP_DT)
    g_len = np.diff(g_off)

    candidates = np.flatnonzero(g_len >= rules.min_steps)
    _add(dropped, "too_short", int(n_raw - len(candidates)))
    results = []
    for c0 in range(0, len(candidates), rules.match_batch):
        part = candidates[c0:c0 + rules.match_batch]
        results += matcher.match_many([g_vals[g_off[i]:g_off[i + 1], :2] for i in part])

    V: dict[str, list] = {k: [] for k in ("track_id", "vtype", "first_step", "n_steps")}
    P: dict[str, list] = {k: [] for k in ("pos", "speed", "edge")}
    prog0: list[int] = []
    R: dict[str, list] = {k: [] for k in ("route_xy", "route_width", "route_edge")}
    route_len = [0]
    kept_routes: list[list[int]] = []
    kept_ids: list[int] = []
    for i, res in zip(candidates, results):
        a, b = int(g_off[i]), int(g_off[i + 1])
        if not res.ok:
            _add(dropped, "off_network")
            continue
        d = res.dist_per_step
        if not np.isfinite(np.median(d)) or np.median(d) > rules.off_network_dist:
            _add(dropped, "off_network")
            continue
        good = (res.edge_per_step >= 0) & (d <= rules.trim_dist)
        gi = np.flatnonzero(good)
        lo, hi = int(gi[0]), int(gi[-1]) + 1
        # interior steps outside the route (partial match) cannot be kept either
        inner_bad = np.flatnonzero(res.edge_per_step[lo:hi] < 0)
        if len(inner_bad):
            ra, rb = _longest_clean_run(res.edge_per_step[lo:hi][1:] >= 0)
            lo, hi = lo + ra, lo + rb
        _add(dropped, "trimmed_points", (b - a) - (hi - lo))
        if hi - lo < rules.min_steps:
            _add(dropped, "too_short")
            continue
        try:
            rxy, rw, re_, _ = net.route_polyline(res.route, ds=rules.route_ds)
        except ValueError:
            _add(dropped, "route_error")
            continue
        pos = g_vals[a + lo:a + hi, :2]
        occ = res.occ_per_step[lo:hi]
        end = np.cumsum(net.edge_length[res.route])
        to_end = end[np.maximum(occ, 0)] - res.arc_per_step[lo:hi]
        prog0.append(_start_prog(rxy.astype(np.float64), re_, res.route, pos[:1], occ[:1],
                                 to_end[:1], rules.route_ds, rules.prog_window))
        V["track_id"].append(int(tracks.track_id[i]))
        V["vtype"].append(int(tracks.vtype[i]))
        V["first_step"].append(int(g_steps[a + lo]))
        V["n_steps"].append(hi - lo)
        P["pos"].append(pos)
        speed = g_vals[a + lo:a + hi, 2]
        _add(dropped, "speed_capped", int((speed > rules.max_speed).sum()))
        P["speed"].append(np.clip(speed, 0.0, rules.max_speed))
        P["edge"].append(res.edge_per_step[lo:hi])
        R["route_xy"].append(rxy)
        R["route_width"].append(rw)
        R["route_edge"].append(re_)
        route_len.append(len(rxy))
        kept_routes.append(res.route)
        kept_ids.append(int(tracks.track_id[i]))
    _check_coverage(raw, job, len(candidates), dropped.get("off_network", 0), geo, x, y,
                    tracks)
    nv = len(V["track_id"])
    n_steps = np.array(V["n_steps"], dtype=np.int32)

    def cat(lst, shape, dtype):
        return np.concatenate(lst).astype(dtype) if lst else np.zeros(shape, dtype)

    pos_all = cat(P["pos"], (0, 2), np.float32)
    speed_all = cat(P["speed"], (0,), np.float32)
    edge_all = cat(P["edge"], (0,), np.int32)
    offset = np.concatenate([[0], np.cumsum(n_steps)[:-1]]).astype(np.int64) if nv else \
        np.zeros(0, np.int64)
    first_step = np.array(V["first_step"], dtype=np.int32)
    route_offset = np.cumsum(route_len).astype(np.int64)
    route_xy = cat(R["route_xy"], (0, 2), np.float32)
    route_width = cat(R["route_width"], (0,), np.float32)
    route_edge = cat(R["route_edge"], (0,), np.int32)
    truth_lights = schedule_from_network(net, time_shift=job.time_shift or 0.0) \
        if net.tl_programs else None
    if job.lights_from_net:
        lights = truth_lights if truth_lights is not None else \
            schedule_from_network(net, time_shift=job.time_shift or 0.0)
    else:
        steps_all = (np.repeat(first_step, n_steps)
                     + np.arange(len(pos_all)) - np.repeat(offset, n_steps)) if nv else \
            np.zeros(0, np.int64)
        lights = estimate_schedule(net, steps_all * STEP_DT, pos_all, speed_all, edge_all,
                                   np.concatenate([offset, [len(pos_all)]]))
    period = PeriodData(
        period_id=pid, n_total_steps=n_total_steps,
        track_id=np.array(V["track_id"], dtype=np.int64),
        vtype=np.array(V["vtype"], dtype=np.int8), first_step=first_step, n_steps=n_steps,
        offset=offset, pos=pos_all, speed=speed_all, edge=edge_all,
        prog=_follow_routes(pos_all, offset, route_offset, route_xy, route_width, route_edge,
                            np.asarray(prog0, np.int64), rules),
        route_offset=route_offset, route_xy=route_xy, route_width=route_width,
        route_edge=route_edge,
        lights=lights, dt=STEP_DT, route_ds=rules.route_ds)
    summary = {"period_id": pid, "raw_file": raw.name, "inputs": job.inputs,
               "n_raw_tracks": n_raw,
               "n_vehicles": nv, "n_total_steps": n_total_steps, "dropped": dropped,
               "lights": "net" if job.lights_from_net else "estimated"}
    # accuracy against ground truth, when the data set has it (synthetic data)
    if job.truth_routes and Path(job.truth_routes).is_file():
        truth = json.loads(Path(job.truth_routes).read_text())
        truth = truth.get("tracks", truth)
        pred, ref = [], []
        for tid, route in zip(kept_ids, kept_routes):
            entry = truth.get(str(tid))
            if entry is None:
                continue
            edges = entry["edges"] if isinstance(entry, dict) else entry
            ref.append([net.edge_index[e] for e in edges if e in net.edge_index])
            pred.append(route)
        tp, fp, fn = _edge_metrics(pred, ref)
        summary["matching"] = {"tp": tp, "fp": fp, "fn": fn, "n_tracks": len(pred)}
    if not job.lights_from_net and truth_lights is not None and job.time_shift is not None:
        summary["lights_accuracy"] = schedule_accuracy(lights, truth_lights, None, 0.0,
                                                       n_total_steps * STEP_DT)
    summary["seconds"] = time.perf_counter() - t_start
    summary["cpu_seconds"] = time.process_time() - c_start
    _save_period_atomically(period, summary, Path(job.out))
    return summary


def _check_coverage(raw: Path, job: _Job, n_matched: int, n_off: int, geo, x: np.ndarray,
                    y: np.ndarray, tracks) -> None:
    """Refuse a file whose off-network share exceeds ``job.max_off_network`` (see module doc).

    Raises:
        ValueError: naming the file, the share, what to check, and where the data lie
            relative to the network's boundary.
    """
    if n_matched == 0 or n_off <= job.max_off_network * n_matched:
        return
    hint = ""
    x0, y0, x1, y1 = geo.conv_boundary
    if x1 > x0 and y1 > y0 and len(x):
        inside = float(np.mean((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)))
        hint = (f"; {100 * inside:.0f} % of its points lie inside the network's boundary, "
                f"data centre lon {float(np.median(tracks.lon)):.5f}, lat "
                f"{float(np.median(tracks.lat)):.5f}")
    raise ValueError(
        f"{raw}: {n_off} of {n_matched} tracks ({100 * n_off / n_matched:.0f} %) lie off the "
        f"network {Path(job.net).name} (allowed: {100 * job.max_off_network:.0f} %, "
        "--max-off-network): the network does not cover this recording; check that --net is "
        "this data set's network and that the file's lat/lon are not swapped" + hint)


def _save_period_atomically(period: PeriodData, summary: dict, out: Path) -> None:
    periods = out / "periods"
    periods.mkdir(parents=True, exist_ok=True)
    tmp = periods / f".{period.period_id}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    period.save(tmp)
    (tmp / "summary.json").write_text(json.dumps(summary, indent=1))
    if os.environ.get(FAULT_ENV) == period.period_id:
        os._exit(17)  # simulate a worker killed mid-way (temp dir left behind)
    final = periods / period.period_id
    if final.exists():  # an incomplete directory (no meta.json) from an older run
        shutil.rmtree(final)
    os.replace(tmp, final)


def _run_job(job: _Job) -> dict:
    return process_file(job)


# ----------------------------------------------------------------------------- resume keys
def file_digest(path: Path) -> dict:
    """``{"bytes", "sha256"}`` of the whole file (streamed): identity by content, not name."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def period_inputs(raw: dict, net: dict, truth: dict | None, lights_from_net: bool,
                  time_shift: float | None, rules: PrepareRules, matcher_kw: dict) -> dict:
    """Everything a prepared period depends on (JSON-able); equal dicts = same period.

    ``raw``, ``net``, ``truth``: :func:`file_digest` of the raw file, the network and the
    ground-truth routes (None without). ``strict`` is left out on purpose: a run that
    succeeds with ``--strict`` writes the same arrays as one without.
    """
    return json.loads(json.dumps({
        "cache_format": CACHE_FORMAT_VERSION, "raw": raw, "network": net,
        "ground_truth": truth, "lights_from_net": bool(lights_from_net),
        "time_shift": time_shift, "rules": asdict(rules),
        "matcher": {str(k): matcher_kw[k] for k in sorted(matcher_kw)},
    }, default=str))


def _differences(old: object, new: object, prefix: str = "") -> list[str]:
    """Human-readable ``key: cache X vs now Y`` lines where two input records differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in sorted(set(old) | set(new)):
            out += _differences(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    if old == new:
        return []
    def short(v: object) -> str:
        t = repr(v)
        return t[:14] + "..." if len(t) > 17 else t
    return [f"{prefix.rstrip('.')}: cache {short(old)} vs now {short(new)}"]


def _stale_reason(period_dir: Path, inputs: dict) -> str | None:
    """Why the done period in ``period_dir`` was not prepared from ``inputs`` (None: it was)."""
    try:
        stored = json.loads((period_dir / "summary.json").read_text()).get("inputs")
    except (OSError, json.JSONDecodeError, AttributeError):
        return "its summary.json is missing or unreadable"
    if not stored:
        return "it has no record of its inputs (prepared by an older lasil-pyg)"
    diff = _differences(stored, inputs)
    if not diff:
        return None
    return "; ".join(diff[:3]) + (f"; and {len(diff) - 3} more" if len(diff) > 3 else "")


def _check_out_dir(out: Path) -> None:
    """Refuse an ``out`` that is neither new/empty nor a (possibly interrupted) cache."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: exists and is not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    man = out / "manifest.json"
    if man.is_file():
        try:
            raw = json.loads(man.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            raw = None
        if not (isinstance(raw, dict) and isinstance(raw.get("format"), int)
                and "periods" in raw and "network" in raw):
            kind = raw.get("format") if isinstance(raw, dict) else None
            what = f"format {kind!r}" if kind else "not a prepared cache's"
            raise FileExistsError(
                f"--out {out}: holds a manifest.json that is not a lasil-pyg cache manifest "
                f"({what}); preparing there would replace it: choose another --out")
        if raw["format"] != CACHE_FORMAT_VERSION:
            raise FileExistsError(f"--out {out}: a cache of format {raw['format']} (this "
                                  f"version writes {CACHE_FORMAT_VERSION}): use a new --out")
        return
    if not (out / "periods").is_dir():
        raise FileExistsError(f"--out {out}: folder is not empty and not a lasil-pyg cache; "
                              "choose a new or empty folder")


# ----------------------------------------------------------------------------- driver
def _synth_manifest(raw_dir: Path) -> dict:
    """Per-file info of a synthetic data set's ``manifest.json`` (next to ``raw/``), if any."""
    for cand in (raw_dir / "manifest.json", raw_dir.parent / "manifest.json"):
        if cand.is_file():
            try:
                return json.loads(cand.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"{cand}: not valid JSON ({err})") from None
    return {}


def _time_shift(meta: dict, name: str) -> float | None:
    files = meta.get("periods", meta.get("files", {}))
    if isinstance(files, list):
        files = {f.get("file", f.get("name", "")): f for f in files}
    entry = files.get(name) or files.get(Path(name).stem)
    if isinstance(entry, dict) and "sumo_time_at_file_start" in entry:
        return float(entry["sumo_time_at_file_start"])
    return None


_NAME_HINT = ("the name gives the period's day (train/test split) and time: rename the file "
              "or move it out of --raw")


def assign_splits(stems: list[str], test_days: int = 1, keep_first_period: bool = False
                  ) -> dict[str, tuple[str, str]]:
    """period id -> (day, split) from pNEUMA file names (see the module docstring).

    Raises:
        ValueError: a name that is not a pNEUMA recording's, or ``test_days`` < 1 or leaving
            no training day (with a single day, ``test_days`` 1 makes every period test).
    """
    from lasil_pyg.data.pneuma import parse_pneuma_filename

    V.require_int(test_days, "--test-days", 1)
    info = {}
    for s in stems:
        try:
            p = parse_pneuma_filename(s if s.endswith(".csv") else f"{s}.csv")
        except ValueError as err:
            raise ValueError(f"{err}; {_NAME_HINT}") from None
        info[s] = (p.date, p.start)
    days = sorted({d for d, _ in info.values()})
    if test_days > max(len(days) - 1, 1):
        raise ValueError(f"--test-days {test_days}: the raw files cover {len(days)} recording "
                         f"day(s) ({', '.join(days)}); at least one day must stay for training "
                         f"(--test-days at most {max(len(days) - 1, 1)})")
    test = set(days[len(days) - test_days:])
    first_day = days[0] if days else None
    first_start = min((st for d, st in info.values() if d == first_day), default=None)
    out = {}
    for s, (d, st) in info.items():
        split = "test" if d in test else "train"
        if not keep_first_period and d == first_day and st == first_start and len(days) > 1:
            split = "excluded"
        out[s] = (d, split)
    return out


def prepare(raw_dir: str | Path, net_path: str | Path, out_dir: str | Path, workers: int = 1,
            lights_from_net: bool = False, test_days: int = 1, keep_first_period: bool = False,
            strict: bool = False, rules: PrepareRules | None = None,
            matcher_kw: dict | None = None, progress: bool = True,
            overwrite: bool = False, max_off_network: float = 0.5) -> CacheManifest:
    """Prepare every ``*.csv`` of ``raw_dir`` into the cache ``out_dir`` (resumable).

    Done periods are reused only when their recorded inputs equal this run's (see the module
    docstring); a mismatch raises ``ValueError`` unless ``overwrite``, which redoes them.
    Returns the written :class:`CacheManifest`.
    """
    from lasil_pyg.roads.network import RoadNetwork

    raw_dir, out = Path(raw_dir), Path(out_dir)
    net_path = Path(net_path)
    if not raw_dir.is_dir():
        raise FileNotFoundError(f"raw directory not found: {raw_dir}")
    if not net_path.is_file():
        raise FileNotFoundError(f"SUMO network file not found: {net_path}")
    files = sorted(p for p in raw_dir.iterdir() if p.suffix == ".csv" and p.is_file())
    if not files:
        raise FileNotFoundError(f"{raw_dir}: no raw *.csv files")
    V.require_int(workers, "--workers", 1)
    V.require_float(max_off_network, "--max-off-network", 0.0, 1.0)
    # names and split first: a file not named like a recording is refused before any work
    from lasil_pyg.data.pneuma import parse_pneuma_filename

    for f in files:
        try:
            parse_pneuma_filename(f)
        except ValueError as err:
            raise ValueError(f"{err}; {_NAME_HINT}") from None
    assign_splits([f.stem for f in files], test_days, keep_first_period)
    _check_out_dir(out)
    net = RoadNetwork.load(net_path)
    net.require_geo()
    rules = rules or PrepareRules()
    matcher_kw = dict(matcher_kw or {})
    meta = _synth_manifest(raw_dir)
    truth_dir = raw_dir.parent / "ground_truth"
    net_digest = file_digest(net_path)
    periods_dir = out / "periods"
    truth: dict[str, str | None] = {}
    inputs: dict[str, dict] = {}
    for f in files:
        tr = truth_dir / f"{f.stem}.routes.json"
        truth[f.stem] = str(tr) if truth_dir.is_dir() else None
        inputs[f.stem] = period_inputs(file_digest(f), net_digest,
                                       file_digest(tr) if tr.is_file() else None,
                                       lights_from_net, _time_shift(meta, f.name), rules,
                                       matcher_kw)
    # done periods must come from the same inputs: checked before anything is written
    todo = []
    for f in files:
        pdir = periods_dir / f.stem
        if not (pdir / "meta.json").is_file():
            todo.append(f)
            continue
        reason = _stale_reason(pdir, inputs[f.stem])
        if reason is None:
            continue
        if not overwrite:
            raise ValueError(f"{pdir}: cached period does not match {f} ({reason}); use a new "
                             "--out, or --overwrite to prepare it again")
        shutil.rmtree(pdir)
        todo.append(f)
    out.mkdir(parents=True, exist_ok=True)
    net_name = "network.net.xml.gz" if net_path.name.endswith(".gz") else "network.net.xml"
    dst = out / net_name
    if not dst.is_file() or file_digest(dst)["sha256"] != net_digest["sha256"]:
        shutil.copyfile(net_path, str(dst) + ".tmp")
        os.replace(str(dst) + ".tmp", dst)
    periods_dir.mkdir(exist_ok=True)
    for stale in periods_dir.glob(".*.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    jobs = [_Job(str(f), str(net_path.resolve()), str(out), lights_from_net,
                 _time_shift(meta, f.name), strict, rules, matcher_kw, truth[f.stem],
                 inputs[f.stem], max_off_network)
            for f in todo]
    bar = _progress(len(files), len(files) - len(todo), progress)
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            process_file(job)
            bar.update(1)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            for _ in pool.imap_unordered(_run_job, jobs):
                bar.update(1)
    bar.close()
    return _write_manifest(out, files, net_name, test_days, keep_first_period,
                           synthetic=str(meta.get("format", "")).startswith("lasil-pyg synthetic"))


def _progress(total: int, done: int, enabled: bool):
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=done, desc="prepare", unit="file",
                    disable=not enabled, file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        class _Bar:
            def update(self, n):
                pass

            def close(self):
                pass
        return _Bar()


def _write_manifest(out: Path, files: list[Path], net_name: str, test_days: int,
                    keep_first_period: bool, synthetic: bool = False) -> CacheManifest:
    splits = assign_splits([f.stem for f in files], test_days, keep_first_period)
    periods, dropped = [], {}
    tp = fp = fn = 0
    light_acc, seconds, cpu = [], {}, {}
    for f in files:
        s = json.loads((out / "periods" / f.stem / "summary.json").read_text())
        day, split = splits[f.stem]
        periods.append(PeriodInfo(period_id=f.stem, day=day, split=split, raw_file=f.name,
                                  n_vehicles=s["n_vehicles"], n_total_steps=s["n_total_steps"]))
        for k, v in s["dropped"].items():
            _add(dropped, k, v)
        if "matching" in s:
            tp += s["matching"]["tp"]
            fp += s["matching"]["fp"]
            fn += s["matching"]["fn"]
        if "lights_accuracy" in s:
            light_acc.append(s["lights_accuracy"])
        seconds[f.stem] = round(s.get("seconds", 0.0), 3)
        cpu[f.stem] = round(s.get("cpu_seconds", 0.0), 3)
    extra: dict = {"seconds_per_period": seconds, "cpu_seconds_per_period": cpu,
                   "rules": asdict(PrepareRules()),
                   # raw files written by `lasil-pyg synth` (labels every result "synthetic")
                   "synthetic": synthetic}
    if tp + fp + fn:
        extra["matching"] = {"edge_precision": tp / max(tp + fp, 1),
                             "edge_recall": tp / max(tp + fn, 1)}
    if light_acc:
        extra["lights_accuracy"] = float(np.mean(light_acc))
    manifest = CacheManifest(periods=periods, network=net_name, dropped=dropped, extra=extra)
    manifest.save(out / "manifest.json")
    return manifest


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--raw", required=True, help="directory of raw pNEUMA *.csv files")
    parser.add_argument("--net", required=True, help="SUMO network (.net.xml[.gz])")
    parser.add_argument("--out", required=True, help="cache directory to write")
    parser.add_argument("--workers", type=V.positive_int, default=1,
                        help="parallel processes (files)")
    parser.add_argument("--lights-from-net", action="store_true",
                        help="take light schedules from the net's tlLogic instead of estimating")
    parser.add_argument("--test-days", type=V.positive_int, default=1,
                        help="the last N recording days form the test split")
    parser.add_argument("--keep-first-period", action="store_true",
                        help="keep the first period of the first day (excluded by default)")
    parser.add_argument("--strict", action="store_true",
                        help="stop at the first malformed raw line instead of skipping it")
    parser.add_argument("--max-off-network", type=V.float_in(0.0, 1.0), default=0.5,
                        metavar="SHARE",
                        help="refuse a raw file when more than this share of its tracks lie "
                             "off the network (default 0.5: the wrong --net, or lat/lon "
                             "swapped)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--overwrite", action="store_true",
                        help="redo cached periods whose raw file, network or options differ "
                             "from this run's (default: refuse them)")


def run(args: argparse.Namespace) -> int:
    try:
        manifest = prepare(args.raw, args.net, args.out, workers=args.workers,
                           lights_from_net=args.lights_from_net, test_days=args.test_days,
                           keep_first_period=args.keep_first_period, strict=args.strict,
                           progress=not args.no_progress, overwrite=args.overwrite,
                           max_off_network=args.max_off_network)
    except (FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"lasil-pyg prepare: error: {err}", file=sys.stderr)
        return 2
    n = sum(p.n_vehicles for p in manifest.periods)
    print(f"prepared {len(manifest.periods)} periods, {n} vehicles -> {args.out}")
    for split in ("train", "test", "excluded"):
        ids = manifest.split(split)
        if ids:
            print(f"  {split}: {len(ids)} periods")
    if manifest.dropped:
        print("  dropped / cut: " + ", ".join(f"{k}={v}" for k, v in
                                              sorted(manifest.dropped.items())))
    if "matching" in manifest.extra:
        m = manifest.extra["matching"]
        print(f"  matching vs ground truth: precision {m['edge_precision']:.3f}, "
              f"recall {m['edge_recall']:.3f}")
    if "lights_accuracy" in manifest.extra:
        print(f"  light state accuracy vs net programs: {manifest.extra['lights_accuracy']:.3f}")
    return 0
