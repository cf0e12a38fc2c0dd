"""Pure, vectorised realism metrics over trajectory arrays.

Every function takes numpy arrays on a common step grid (``STEP_DT`` = 0.4 s apart) and
returns plain floats / arrays; nothing here knows about simulators, SUMO or checkpoints.

Conventions (``T`` steps, ``A`` agents, ``E`` network edges, ``K`` rollouts):

- positions ``pos [T, A, 2]`` in network metres, NaN where the agent is not present;
- masks ``[T, A]`` bool, True where the agent is present (``present(pos)`` derives it);
- edge assignments ``[T, A]`` int, index into ``RoadNetwork.edge_ids``, ``-1`` = none.
  Simulated and recorded positions must be assigned to edges *by the same function*
  (``RoadNetwork.nearest_edge`` in :mod:`lasil_pyg.evaluate`), so that recorded data scored
  against itself gives exactly zero error;
- an evaluation ``area`` is a bool ``[E]`` mask of edges (default: all edges).

Paper metrics: :func:`position_rmse`, :func:`velocity_rmse`, :func:`min_ade`,
:func:`offroad_rate` (short term, 20 s) and :func:`density_rmse`, :func:`speed_rmse`,
:func:`offroad_rate` (long term, 800 s). Beyond the paper: :func:`distribution_distance`
over :func:`kinematics` and :func:`leader_gaps`, :func:`destination_reached_share`,
:func:`collision_rate` (oriented box overlap per step) and :func:`stuck_vehicles`. Sanity
(flags of :mod:`lasil_pyg.evaluate`): :func:`overspeed_share`, :func:`peak_speed`.
"""

from __future__ import annotations

import numpy as np

from lasil_pyg.features import STEP_DT, VEHICLE_LENGTH_M, VEHICLE_WIDTH_M

OFFROAD_THRESHOLD_M = 1.5


# ---------------------------------------------------------------- helpers
def present(pos: np.ndarray) -> np.ndarray:
    """[T, A, 2] positions -> [T, A] bool mask of finite positions."""
    pos = np.asarray(pos)
    if pos.shape[-1:] == (2,):  # ~20x faster than a reduction over a length-2 axis
        return np.isfinite(pos[..., 0]) & np.isfinite(pos[..., 1])
    return np.isfinite(pos).all(axis=-1)


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis: ``np.linalg.norm(v, axis=-1)``, bit for bit (the
    same squares, sum and root), about 7x faster when that axis has length 2."""
    v = np.asarray(v)
    if v.shape[-1:] == (2,):
        x, y = v[..., 0], v[..., 1]
        return np.sqrt(x * x + y * y)
    return np.linalg.norm(v, axis=-1)


def _mean_over_steps(per_step: np.ndarray, valid: np.ndarray) -> float:
    """Mean of ``per_step [T]`` over steps where ``valid [T]``; NaN when none is valid."""
    if not valid.any():
        return float("nan")
    return float(per_step[valid].mean())


def _rmse_per_step(err_sq: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[T, A] squared errors, [T, A] mask -> ([T] root-mean over masked agents, [T] valid)."""
    n = mask.sum(axis=1)
    s = np.where(mask, err_sq, 0.0).sum(axis=1)
    return np.sqrt(s / np.maximum(n, 1)), n > 0


def velocities(pos: np.ndarray, dt: float = STEP_DT) -> np.ndarray:
    """[T, A, 2] positions (m) -> [T-1, A, 2] velocity vectors (m/s), backward differences.

    Row ``t`` is ``(pos[t+1] - pos[t]) / dt``; NaN where either position is missing.
    """
    return np.diff(pos, axis=0) / dt


# ---------------------------------------------------------------- short term
def position_rmse(sim: np.ndarray, rec: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Position RMSE (m) as the paper defines it: pooled over agents and steps.

    ``sqrt(mean over every agent-step present in both of |sim - rec|^2)``; NaN when no
    agent-step is scored.

    Args:
        sim, rec: [T, A, 2] positions (m), NaN where absent.
        mask: optional [T, A] bool restricting the agents scored (AND with presence in both).
    """
    m = present(sim) & present(rec)
    if mask is not None:
        m &= mask
    n = int(m.sum())
    if n == 0:
        return float("nan")
    err = np.where(m[..., None], sim - rec, 0.0)
    return float(np.sqrt((err ** 2).sum() / n))


def velocity_rmse(sim: np.ndarray, rec: np.ndarray, mask: np.ndarray | None = None,
                  dt: float = STEP_DT) -> float:
    """Velocity RMSE (m/s): :func:`position_rmse` (pooled) of the velocity vectors.

    Velocities are finite differences over one step (``(p[t+1] - p[t]) / dt``, so ``T-1``
    rows); the optional ``mask [T, A]`` must hold at both ends of a difference.
    """
    vs, vr = velocities(sim, dt), velocities(rec, dt)
    m = None if mask is None else mask[1:] & mask[:-1]
    return position_rmse(vs, vr, m)


def min_ade(sims: np.ndarray, rec: np.ndarray, mask: np.ndarray | None = None) -> float:
    """minADE_K (m) as the paper defines it: per agent the minimum over the K rollouts of its
    average displacement error, averaged over the agents present at **every** step of
    **every** rollout and of the record (so each agent's ADEs cover the same steps and the
    minimum compares like with like). NaN when no agent qualifies.

    Args:
        sims: [K, T, A, 2] positions of K independent rollouts.
        rec: [T, A, 2] recorded positions.
        mask: optional [T, A] restriction (an agent must hold it at every step too).
    """
    m = present(sims) & present(rec)[None]
    if mask is not None:
        m &= mask[None]
    keep = m.all(axis=(0, 1))  # [A]
    if not keep.any():
        return float("nan")
    d = _norm(sims[:, :, keep] - rec[None][:, :, keep])  # [K, T, A']
    return float(d.mean(axis=1).min(axis=0).mean())


def offroad_rate(pos: np.ndarray, surface, mask: np.ndarray | None = None,
                 threshold: float = OFFROAD_THRESHOLD_M) -> float:
    """Off-road rate: share of agent-steps farther than ``threshold`` m from the road surface.

    Args:
        pos: [T, A, 2] (or [N, 2]) positions, NaN where absent.
        surface: a :class:`~lasil_pyg.roads.surface.RoadSurface` (``distance_to_road``).
        mask: optional restriction, same leading shape as ``pos``.
    """
    m = present(pos)
    if mask is not None:
        m &= mask
    pts = pos[m]
    if len(pts) == 0:
        return float("nan")
    return float((surface.distance_to_road(pts.astype(np.float64)) > threshold).mean())


# ---------------------------------------------------------------- long term
def edge_density(edge: np.ndarray, lane_length_m: np.ndarray,
                 mask: np.ndarray | None = None) -> np.ndarray:
    """Road density (veh/km) per step and edge.

    Args:
        edge: [T, A] int edge of every agent-step (-1 = none).
        lane_length_m: [E] total lane length of each edge (sum over its lanes, m).
        mask: optional [T, A] bool of agent-steps to count (default: ``edge >= 0``).

    Returns:
        [T, E] float64: number of vehicles on the edge / its total lane length in km.
    """
    T = edge.shape[0]
    E = len(lane_length_m)
    m = edge >= 0
    if mask is not None:
        m &= mask
    t = np.broadcast_to(np.arange(T)[:, None], edge.shape)
    counts = np.bincount((t[m] * E + edge[m]).astype(np.int64), minlength=T * E).reshape(T, E)
    return counts / (np.asarray(lane_length_m, dtype=np.float64) / 1000.0)


def edge_mean_speed(edge: np.ndarray, speed: np.ndarray,
                    mask: np.ndarray | None = None, n_edges: int | None = None):
    """Mean speed (m/s) per step and edge.

    Args:
        edge: [T, A] int edge (-1 = none); speed: [T, A] m/s (NaN = unknown).
        n_edges: E (default ``edge.max() + 1``).

    Returns:
        ``(mean [T, E] float64, NaN where empty; count [T, E] int)``.
    """
    T = edge.shape[0]
    E = int(edge.max()) + 1 if n_edges is None else int(n_edges)
    m = (edge >= 0) & np.isfinite(speed)
    if mask is not None:
        m &= mask
    t = np.broadcast_to(np.arange(T)[:, None], edge.shape)
    key = (t[m] * E + edge[m]).astype(np.int64)
    cnt = np.bincount(key, minlength=T * E).reshape(T, E)
    tot = np.bincount(key, weights=speed[m], minlength=T * E).reshape(T, E)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    return mean, cnt


def density_rmse(sim_density: np.ndarray, rec_density: np.ndarray,
                 area: np.ndarray | None = None) -> float:
    """Road density RMSE (veh/km): per step the RMSE over the area's edges, mean over steps.

    Args:
        sim_density, rec_density: [T, E] from :func:`edge_density`.
        area: optional [E] bool evaluation area (default all edges).
    """
    if area is None:
        area = np.ones(sim_density.shape[1], dtype=bool)
    diff = sim_density[:, area] - rec_density[:, area]
    if diff.size == 0:
        return float("nan")
    return float(np.sqrt((diff ** 2).mean(axis=1)).mean())


def speed_rmse(sim_speed: np.ndarray, rec_speed: np.ndarray,
               area: np.ndarray | None = None) -> float:
    """Road speed RMSE (m/s) over edge mean speeds.

    Per step, the RMSE between simulated and recorded mean edge speed over the area's edges
    occupied in both (finite in both ``[T, E]`` inputs of :func:`edge_mean_speed`); then the
    mean over steps with at least one such edge.
    """
    if area is None:
        area = np.ones(sim_speed.shape[1], dtype=bool)
    s, r = sim_speed[:, area], rec_speed[:, area]
    both = np.isfinite(s) & np.isfinite(r)
    per_step, valid = _rmse_per_step(np.where(both, (s - r) ** 2, 0.0), both)
    return _mean_over_steps(per_step, valid)


def speeds(pos: np.ndarray, dt: float = STEP_DT) -> np.ndarray:
    """[T, A, 2] positions -> [T, A] speed (m/s) at each step.

    Backward difference ``|p[t] - p[t-1]| / dt``; at an agent's first present step the forward
    difference; NaN when the agent is present at a single step only (or absent).
    """
    d = _norm(np.diff(pos, axis=0)) / dt  # [T-1, A]
    out = np.full(pos.shape[:2], np.nan)
    out[1:] = d
    first = np.isnan(out) & present(pos)
    fwd = np.full(pos.shape[:2], np.nan)
    fwd[:-1] = d
    out[first] = fwd[first]
    return out


# ---------------------------------------------------------------- beyond the paper
def _ffill_time(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Forward-fill ``x [T, A, ...]`` along time where ``ok [T, A]`` is False (vectorised)."""
    T = x.shape[0]
    idx = np.where(ok, np.arange(T)[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    return np.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=0)


def headings(pos: np.ndarray, min_disp: float = 0.05) -> np.ndarray:
    """[T, A, 2] positions -> [T, A, 2] unit heading from the motion.

    The direction of the next displacement (the previous one at the last step); while the
    displacement is below ``min_disp`` m the last known heading is kept (before the first
    motion, the first one's); NaN for an agent that never moves.
    """
    d = np.full(pos.shape, np.nan)
    d[:-1] = np.diff(pos, axis=0)
    d[-1] = d[-2] if len(pos) > 1 else np.nan
    # a vehicle's last present step looks back
    last = present(pos) & ~present(d)
    d[1:][last[1:]] = (pos[1:] - pos[:-1])[last[1:]]
    n = _norm(d)
    ok = np.isfinite(n) & (n >= min_disp)
    h = np.where(ok[..., None], d / np.where(ok, n, 1.0)[..., None], np.nan)
    h = _ffill_time(h, ok)
    # a vehicle standing still since its entry takes the heading of its first motion
    h = np.where(np.isfinite(h), h, _ffill_time(h[::-1], ok[::-1])[::-1])
    return np.where(present(pos)[..., None], h, np.nan)


def kinematics(pos: np.ndarray, dt: float = STEP_DT) -> dict[str, np.ndarray]:
    """Scalar speed (m/s), longitudinal acceleration (m/s²) and jerk (m/s³) samples.

    From successive finite differences of the positions (speed over one step, acceleration
    the difference of consecutive speeds, jerk of consecutive accelerations). Returns flat
    arrays of the finite samples, keyed ``speed``, ``acceleration``, ``jerk``.
    """
    v = _norm(velocities(pos, dt))
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    return {k: x[np.isfinite(x)] for k, x in (("speed", v), ("acceleration", a), ("jerk", j))}


def _point_pairs(xy: np.ndarray, t: np.ndarray, radius: float, k: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(p, q)`` of point indices at the same step closer than ``radius`` m.

    ``xy [n, 2]`` positions of points at steps ``t [n]`` (n >= 2). A KD-tree over ``(x, y,
    t * 1e6)`` keeps different steps apart, so all steps are searched at once. With ``k``,
    each point's ``k`` nearest others within ``radius`` (``p`` the point, ``q`` its
    neighbour, in the tree's order: a pair may come twice); without, every pair once.
    """
    from scipy.spatial import cKDTree

    pts = np.concatenate([xy, (t * 1e6)[:, None]], axis=1)
    tree = cKDTree(pts)
    if k is not None:
        d, nb = tree.query(pts, k=min(k + 1, len(pts)), distance_upper_bound=radius)
        src = np.broadcast_to(np.arange(len(pts))[:, None], nb.shape)
        ok = np.isfinite(d) & (nb != src) & (nb < len(pts))
        return src[ok], nb[ok]
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    return pairs[:, 0], pairs[:, 1]


def _agent_ordered_pairs(xy: np.ndarray, t: np.ndarray, a: np.ndarray, radius: float,
                         k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_point_pairs` of the points ``(t, a)`` (agent ``a [n]`` at step ``t [n]``,
    positions ``xy [n, 2]``), each pair as ``(lo, hi)`` with agent ``a[lo] < a[hi]``: the
    order in which the metrics meet candidates (it breaks exact ties). Empty for < 2 points."""
    if len(t) < 2:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    p, q = _point_pairs(xy, t, radius, k)
    low = a[p] < a[q]
    return np.where(low, p, q), np.where(low, q, p)


def leaders(pos: np.ndarray, vtype: np.ndarray | None = None, max_gap: float = 80.0,
            lateral_tol: float = 1.0, n_candidates: int = 16,
            heading: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Leader of every agent-step and the bumper-to-bumper gap (m) to it.

    The leader of ``i`` is the nearest present agent ``j`` ahead along ``i``'s heading
    (:func:`headings`; longitudinal offset > 0) whose lateral offset is below the sum of the
    half widths plus ``lateral_tol`` and whose heading is within 45° of ``i``'s, with a gap
    below ``max_gap``. The gap is the longitudinal offset minus the two half lengths
    (``features.VEHICLE_LENGTH_M``; cars when ``vtype [A]`` is not given). Candidates are
    each agent's ``n_candidates`` nearest others at the same step. ``heading`` [T, A, 2]:
    :func:`headings` of ``pos`` when the caller has it already (not recomputed).

    Returns ``(gap [T, A] float, NaN without leader; leader [T, A] int, -1 without)``.
    """
    T, A = pos.shape[:2]
    vt = np.zeros(A, dtype=np.int64) if vtype is None else np.asarray(vtype, dtype=np.int64)
    half_len = np.asarray(VEHICLE_LENGTH_M)[vt] / 2
    half_wid = np.asarray(VEHICLE_WIDTH_M)[vt] / 2
    out_gap = np.full((T, A), np.nan)
    out_lead = np.full((T, A), -1, dtype=np.int64)
    t, a = np.nonzero(present(pos))  # the present agent-steps ("points"), row-major
    if len(t) < 2:
        return out_gap, out_lead
    # gathers and column arithmetic on the compact [n] point arrays: 2-D fancy indexing into
    # [T, A, 2] and sums over a length-2 axis cost several times more (same values)
    xy, hd = pos[t, a], (headings(pos) if heading is None else heading)[t, a]
    lo, hi = _agent_ordered_pairs(xy, t, a, max_gap + 2 * max(VEHICLE_LENGTH_M),
                                  k=n_candidates)
    # both directions of every pair: follower, candidate leader (lower agent first)
    fp, lp = np.concatenate([lo, hi]), np.concatenate([hi, lo])
    f, l = a[fp], a[lp]
    hf0, hf1 = hd[fp, 0], hd[fp, 1]
    r0, r1 = xy[lp, 0] - xy[fp, 0], xy[lp, 1] - xy[fp, 1]
    lon = r0 * hf0 + r1 * hf1
    lat = np.abs(r0 * hf1 - r1 * hf0)
    gap = lon - half_len[f] - half_len[l]
    ok = ((lon > 0) & (lat < half_wid[f] + half_wid[l] + lateral_tol)
          & (hf0 * hd[lp, 0] + hf1 * hd[lp, 1] > np.cos(np.pi / 4)) & (gap < max_gap))
    fp, l, gap = fp[ok], l[ok], gap[ok]
    if len(fp):
        # nearest candidate per follower point: sort by point (= by (t, f)) then gap, keep
        # the first of each point
        order = np.lexsort((gap, fp))
        first = np.ones(len(order), dtype=bool)
        first[1:] = fp[order][1:] != fp[order][:-1]
        sel = order[first]
        out_gap[t[fp[sel]], a[fp[sel]]] = gap[sel]
        out_lead[t[fp[sel]], a[fp[sel]]] = l[sel]
    return out_gap, out_lead


def leader_gaps(pos: np.ndarray, vtype: np.ndarray | None = None, max_gap: float = 80.0,
                lateral_tol: float = 1.0, heading: np.ndarray | None = None) -> np.ndarray:
    """[T, A] bumper-to-bumper gap (m) to the leader (see :func:`leaders`); NaN without."""
    return leaders(pos, vtype, max_gap, lateral_tol, heading=heading)[0]


DEFAULT_BINS: dict[str, np.ndarray] = {
    "speed": np.linspace(0.0, 25.0, 51),
    "acceleration": np.linspace(-6.0, 6.0, 49),
    "jerk": np.linspace(-20.0, 20.0, 41),
    "gap": np.linspace(-5.0, 80.0, 86),
}
"""Fixed histogram bins (units of the quantity) used by :func:`distribution_distance`."""


def distribution_distance(sim: np.ndarray, rec: np.ndarray, bins: np.ndarray) -> dict[str, float]:
    """Distances between two 1-D sample sets on fixed ``bins`` (values clipped into range).

    Returns ``w1`` (Wasserstein-1 of the binned distributions, in the samples' unit:
    ``sum |CDF_sim - CDF_rec| * bin width``) and ``jsd`` (Jensen-Shannon divergence in bits,
    in [0, 1]). NaN when either set is empty.
    """
    sim = np.clip(np.asarray(sim, dtype=np.float64), bins[0], bins[-1])
    rec = np.clip(np.asarray(rec, dtype=np.float64), bins[0], bins[-1])
    if sim.size == 0 or rec.size == 0:
        return {"w1": float("nan"), "jsd": float("nan")}
    p = np.histogram(sim, bins)[0].astype(np.float64)
    q = np.histogram(rec, bins)[0].astype(np.float64)
    p, q = p / p.sum(), q / q.sum()
    w1 = float((np.abs(np.cumsum(p) - np.cumsum(q))[:-1] * np.diff(bins)[:-1]).sum())
    mix = (p + q) / 2

    def kl(a: np.ndarray) -> float:
        nz = a > 0
        return float((a[nz] * np.log2(a[nz] / mix[nz])).sum())

    return {"w1": w1, "jsd": max(0.0, 0.5 * kl(p) + 0.5 * kl(q))}


def destination_reached_share(pos: np.ndarray, destination: np.ndarray,
                              eligible: np.ndarray | None = None,
                              threshold: float = 10.0) -> float:
    """Share of vehicles whose last present position is within ``threshold`` m of their goal.

    Args:
        pos: [T, A, 2] positions; destination: [A, 2] goals (last recorded positions).
        eligible: optional [A] bool, the vehicles expected to finish inside the window
            (e.g. those whose recording ends inside it); default all present at least once.
    """
    m = present(pos)
    seen = m.any(axis=0)
    last_t = np.where(seen, m.shape[0] - 1 - np.argmax(m[::-1], axis=0), 0)
    last = pos[last_t, np.arange(pos.shape[1])]
    ok = seen if eligible is None else seen & eligible
    if not ok.any():
        return float("nan")
    return float((_norm(last[ok] - destination[ok]) <= threshold).mean())


def _box_corners(p: np.ndarray, h: np.ndarray, half_len: np.ndarray, half_wid: np.ndarray):
    """[..., 2] centres/headings, [...] half sizes -> [..., 4, 2] oriented box corners."""
    n = np.stack([-h[..., 1], h[..., 0]], axis=-1)
    sl = np.array([1, 1, -1, -1])[:, None]
    sw = np.array([1, -1, -1, 1])[:, None]
    return (p[..., None, :] + sl * (half_len[..., None, None] * h[..., None, :])
            + sw * (half_wid[..., None, None] * n[..., None, :]))


def _project(corners: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """[n, 4, 2] corners on [n, 4, 2] axes -> [n, axis, corner] projections:
    ``np.einsum("nkd,nad->nak", corners, axes)`` bit for bit (two products and one sum),
    about 2x faster."""
    return (corners[:, None, :, 0] * axes[:, :, None, 0]
            + corners[:, None, :, 1] * axes[:, :, None, 1])


def _max4(v: np.ndarray) -> np.ndarray:
    """``v.max(-1)`` of a last axis of length 4 (exact; ~5x faster than the reduction)."""
    return np.maximum(np.maximum(v[..., 0], v[..., 1]), np.maximum(v[..., 2], v[..., 3]))


def _min4(v: np.ndarray) -> np.ndarray:
    """``v.min(-1)`` of a last axis of length 4 (exact)."""
    return np.minimum(np.minimum(v[..., 0], v[..., 1]), np.minimum(v[..., 2], v[..., 3]))


def collision_rate(pos: np.ndarray, vtype: np.ndarray | None = None,
                   heading: np.ndarray | None = None) -> dict[str, float]:
    """Collision proxy: overlap of oriented vehicle boxes, evaluated independently per step.

    Boxes use ``features.VEHICLE_LENGTH_M / VEHICLE_WIDTH_M`` of ``vtype [A]`` (cars when not
    given), centred on the position, oriented along :func:`headings`. Two boxes collide when no
    separating axis exists among their 4 edge normals (SAT). Not sticky: an agent counts at the
    steps it overlaps another only. ``heading`` [T, A, 2]: :func:`headings` of ``pos`` when
    the caller has it already.

    Returns ``rate`` (share of present agent-steps that overlap some other box),
    ``pairs_per_step`` (mean number of overlapping pairs per step with anyone present) and
    ``vehicles`` (share of agents involved at least once).
    """
    T, A = pos.shape[:2]
    vt = np.zeros(A, dtype=np.int64) if vtype is None else np.asarray(vtype, dtype=np.int64)
    hl = np.asarray(VEHICLE_LENGTH_M)[vt] / 2
    hw = np.asarray(VEHICLE_WIDTH_M)[vt] / 2
    h = headings(pos) if heading is None else heading
    m = present(pos) & present(h)
    hit = np.zeros((T, A), dtype=bool)
    n_pairs = 0
    t, a = np.nonzero(m)  # the agent-steps with a position and a heading ("points")
    # gathers from the compact point arrays (as in :func:`leaders`; same values)
    xy, hd = pos[t, a], h[t, a]
    p, q = _agent_ordered_pairs(xy, t, a, 2 * float(np.hypot(hl, hw).max()) if A else 1.0)
    if len(p):
        ti, ii, jj = t[p], a[p], a[q]
        hi, hj = hd[p], hd[q]
        ci = _box_corners(xy[p], hi, hl[ii], hw[ii])  # [n, 4, 2]
        cj = _box_corners(xy[q], hj, hl[jj], hw[jj])
        axes = np.stack([hi, np.stack([-hi[:, 1], hi[:, 0]], -1),
                         hj, np.stack([-hj[:, 1], hj[:, 0]], -1)], axis=1)  # [n, 4, 2]
        pi, pj = _project(ci, axes), _project(cj, axes)  # [n, axis, corner]
        sep = (_max4(pi) < _min4(pj)) | (_max4(pj) < _min4(pi))  # [n, axis]
        coll = ~(sep[:, 0] | sep[:, 1] | sep[:, 2] | sep[:, 3])
        n_pairs = int(coll.sum())
        hit[ti[coll], ii[coll]] = True
        hit[ti[coll], jj[coll]] = True
    n_present = int(m.sum())
    steps_with = int(m.any(axis=1).sum())
    return {
        "rate": hit.sum() / n_present if n_present else float("nan"),
        "pairs_per_step": n_pairs / steps_with if steps_with else float("nan"),
        "vehicles": float(hit.any(0)[m.any(0)].mean()) if m.any() else float("nan"),
    }


def stuck_vehicles(pos: np.ndarray, dt: float = STEP_DT, min_speed: float = 0.1,
                   min_duration_s: float = 120.0) -> int:
    """Number of agents that stand still (speed < ``min_speed``) for at least
    ``min_duration_s`` consecutive seconds (longer than any light cycle's red)."""
    v = speeds(pos, dt)
    still = (v < min_speed).astype(np.int64)  # NaN compares False
    # length of the current run of still steps, vectorised: cumsum reset at non-still steps
    c = np.cumsum(still, axis=0)
    reset = np.where(still == 0, c, 0)
    np.maximum.accumulate(reset, axis=0, out=reset)
    run = c - reset
    return int((run.max(axis=0) * dt >= min_duration_s).sum()) if len(pos) else 0


PHYSICAL_SPEED_MAX_MS = 40.0
"""Fastest physically plausible speed between two steps (144 km/h, as ``prepare``'s jump
rule): a simulated agent faster than this has jumped, not driven."""


def _step_speeds(pos: np.ndarray, dt: float) -> np.ndarray:
    """``[..., T, A, 2]`` -> ``[..., T-1, A]`` speed between consecutive steps (NaN where
    either position is missing)."""
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape[-3] < 2:
        return np.zeros(pos.shape[:-3] + (0,) + pos.shape[-2:-1])
    return _norm(np.diff(pos, axis=-3)) / dt


def overspeed_share(pos: np.ndarray, dt: float = STEP_DT,
                    max_speed: float = PHYSICAL_SPEED_MAX_MS) -> float:
    """Share of agent-step transitions faster than ``max_speed`` (m/s).

    ``pos`` is ``[T, A, 2]`` or ``[K, T, A, 2]`` (K rollouts, differenced along T only); a
    transition counts where the agent is present at both steps. NaN when there is none.
    """
    v = _step_speeds(pos, dt)
    ok = np.isfinite(v)
    n = int(ok.sum())
    return float(np.count_nonzero(v[ok] > max_speed) / n) if n else float("nan")


def peak_speed(pos: np.ndarray, dt: float = STEP_DT) -> float:
    """Largest speed (m/s) between two consecutive steps of any agent; NaN when none."""
    v = _step_speeds(pos, dt)
    ok = np.isfinite(v)
    return float(v[ok].max()) if ok.any() else float("nan")


# ---------------------------------------------------------------- aggregation
def recorded_grid(period, steps: np.ndarray, agents: np.ndarray, dtype=np.float64
                  ) -> np.ndarray:
    """Recorded positions of period vehicles ``agents [A]`` at ``steps [T]`` -> [T, A, 2]
    (``dtype``, float64 by default; the stored float32 values either way), NaN where a vehicle
    is not recorded (a pure gather, see ``PeriodData.point_index``). ``Rollout.recorded`` is
    this, in float32."""
    idx, valid = period.point_index(np.asarray(agents), np.asarray(steps))
    pos = np.asarray(period.pos)[idx].astype(dtype)  # [A, T, 2]
    pos[~valid] = np.nan
    return pos.transpose(1, 0, 2)


ON_EDGE_TOLERANCE_M = 0.5
"""A point counts as on an edge when it is within this distance of the edge's lanes (the
lane polygons span the road width; the tolerance absorbs tracking noise at the kerb)."""


def nearest_edges(pos: np.ndarray, edge_fn) -> tuple[np.ndarray, np.ndarray]:
    """[T, A] nearest edge (-1 where absent) and [T, A] its distance (0 when ``edge_fn``
    returns no distances, inf where absent) of every agent-step."""
    m = present(pos)
    edge = np.full(m.shape, -1, dtype=np.int64)
    dist = np.full(m.shape, np.inf)
    if m.any():
        res = edge_fn(pos[m])
        if isinstance(res, tuple):
            edge[m] = np.asarray(res[0], dtype=np.int64)
            dist[m] = np.asarray(res[1], dtype=np.float64)
        else:
            edge[m] = np.asarray(res, dtype=np.int64)
            dist[m] = 0.0
    return edge, dist


def assign_edges(pos: np.ndarray, edge_fn, max_dist: float | None = None) -> np.ndarray:
    """[T, A, 2] positions -> [T, A] int edge per present agent-step (-1 elsewhere).

    ``edge_fn(points [N, 2])`` returns ``edge [N] int`` or ``(edge [N], dist [N])`` (e.g.
    ``net.nearest_edge``: the distance to the edge's lane polygons, 0 on the road). With
    ``max_dist`` (and distances), points farther than that from their nearest edge get -1:
    they lie within no edge's road width.
    """
    edge, dist = nearest_edges(pos, edge_fn)
    if max_dist is None:
        return edge
    return on_road_edges(edge, dist, max_dist)


def on_road_edges(edge: np.ndarray, dist: np.ndarray,
                  max_dist: float = ON_EDGE_TOLERANCE_M) -> np.ndarray:
    """:func:`nearest_edges`' ``edge`` where ``dist <= max_dist``, -1 elsewhere (off every
    edge's road width, or absent)."""
    return np.where(dist <= max_dist, edge, -1)


def short_term_scores(sims: np.ndarray, rec: np.ndarray, surface,
                      dt: float = STEP_DT) -> dict[str, float]:
    """The paper's short-term metrics of K rollouts ``sims [K, T, A, 2]`` vs ``rec [T, A, 2]``.

    ``pos_rmse`` (m) and ``vel_rmse`` (m/s) are pooled over agents and steps in each
    rollout and averaged over the K rollouts, ``min_ade`` (m) is :func:`min_ade`,
    ``offroad`` the share of simulated agent-steps over all rollouts farther than 1.5 m from
    the road.
    """
    return {
        "pos_rmse": float(np.nanmean([position_rmse(s, rec) for s in sims])),
        "vel_rmse": float(np.nanmean([velocity_rmse(s, rec, dt=dt) for s in sims])),
        "min_ade": min_ade(sims, rec),
        "offroad": offroad_rate(sims.reshape(-1, sims.shape[-2], 2), surface),
    }


def long_term_scores(sim: np.ndarray, rec: np.ndarray, surface, edge_fn,
                     lane_length_m: np.ndarray, area: np.ndarray | None = None,
                     vtype: np.ndarray | None = None, destination: np.ndarray | None = None,
                     eligible: np.ndarray | None = None, dt: float = STEP_DT,
                     extended: bool = True,
                     sim_nearest: tuple[np.ndarray, np.ndarray] | None = None,
                     rec_edges: np.ndarray | None = None, sim_gaps: np.ndarray | None = None,
                     rec_gaps: np.ndarray | None = None,
                     sim_heading: np.ndarray | None = None) -> dict[str, float]:
    """Long-term metrics of one rollout ``sim [T, A, 2]`` against the record ``rec [T, A, 2]``.

    Paper metrics: ``density_rmse`` (veh/km), ``speed_rmse`` (m/s; speeds from
    :func:`speeds`), ``offroad`` (share), restricted to ``area [E]``. Density and speed count
    only the agent-steps within an edge's road width (``edge_fn`` returning distances,
    :data:`ON_EDGE_TOLERANCE_M`), so a vehicle far off the road adds to no edge instead of
    to the nearest one; off-road counts the agent-steps whose *nearest* edge is in the area.
    With ``extended``:
    ``w1_*``/``jsd_*`` of speed, acceleration, jerk and leader gap, ``reached`` (see
    :func:`destination_reached_share`), ``collision`` (:func:`collision_rate` ``rate``) and
    ``stuck`` (:func:`stuck_vehicles`) of the simulation.

    The edge queries are the expensive part: a caller that needs them too (e.g. for maps)
    passes ``sim_nearest`` (:func:`nearest_edges` of ``sim``) and ``rec_edges``
    (:func:`assign_edges` of ``rec`` with :data:`ON_EDGE_TOLERANCE_M`) instead of having
    them computed twice; ``edge_fn`` is then not called. Likewise ``sim_gaps`` /
    ``rec_gaps`` (:func:`leader_gaps` of ``sim`` / ``rec`` with ``vtype``) and
    ``sim_heading`` (:func:`headings` of ``sim``, shared by the leader search and the
    collision proxy).
    """
    E = len(lane_length_m)
    area = np.ones(E, dtype=bool) if area is None else np.asarray(area, dtype=bool)
    # one nearest-edge query per position set: the nearest edge (for the off-road area test)
    # and, from its distance, the on-road assignment (for density and speed)
    near_s, dist_s = nearest_edges(sim, edge_fn) if sim_nearest is None else sim_nearest
    es = on_road_edges(near_s, dist_s)
    er = assign_edges(rec, edge_fn, ON_EDGE_TOLERANCE_M) if rec_edges is None else rec_edges
    in_s = (es >= 0) & area[np.maximum(es, 0)]
    in_r = (er >= 0) & area[np.maximum(er, 0)]
    ds, dr = edge_density(es, lane_length_m, in_s), edge_density(er, lane_length_m, in_r)
    vs_mean = edge_mean_speed(es, speeds(sim, dt), in_s, E)[0]
    vr_mean = edge_mean_speed(er, speeds(rec, dt), in_r, E)[0]
    near_in = (near_s >= 0) & area[np.maximum(near_s, 0)]
    out = {
        "density_rmse": density_rmse(ds, dr, area),
        "speed_rmse": speed_rmse(vs_mean, vr_mean, area),
        "offroad": offroad_rate(sim, surface, near_in),
    }
    if not extended:
        return out
    ks, kr = kinematics(sim, dt), kinematics(rec, dt)
    if sim_heading is None:
        sim_heading = headings(sim)  # one for the leader search and the collision proxy
    ks["gap"] = leader_gaps(sim, vtype, heading=sim_heading) if sim_gaps is None else sim_gaps
    kr["gap"] = leader_gaps(rec, vtype) if rec_gaps is None else rec_gaps
    for name, bins in DEFAULT_BINS.items():
        a, b = ks[name], kr[name]
        dd = distribution_distance(a[np.isfinite(a)], b[np.isfinite(b)], bins)
        out[f"w1_{name}"], out[f"jsd_{name}"] = dd["w1"], dd["jsd"]
    if destination is not None:
        out["reached"] = destination_reached_share(sim, destination, eligible)
    out["collision"] = collision_rate(sim, vtype, heading=sim_heading)["rate"]
    out["stuck"] = float(stuck_vehicles(sim, dt))
    return out
