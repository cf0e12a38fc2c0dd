"""Scene graphs: every vehicle present at one step, as a :class:`torch_geometric.data.Data`.

The attributes, shapes, units and context column slices are defined once, in
:mod:`lasil_pyg.features` (``FEATURE_LAYOUT_VERSION``); this module only fills them.
Scenes batch with :class:`torch_geometric.data.Batch` / :class:`torch_geometric.loader.DataLoader`.

Agent frame
    origin ``o`` = current position + isotropic Gaussian noise (``SceneConfig.origin_noise_std``,
    0 allowed), heading ``(c, s)`` = unit vector from ``o`` to the destination (the end of the
    route). World -> frame: ``p_f = R^T (p_w - o)`` with ``R = [[c, -s], [s, c]]``.
    Degenerate heading (destination within 1 m of the origin): the direction of the last
    observed displacement of at least 5 cm (current position minus the most recent valid
    earlier position that is that far away), else ``(1, 0)``.

Edges
    directed, source ``j`` -> target ``i``, from each of the ``max_neighbors`` nearest other
    agents whose origin lies within ``radius`` of ``i``'s origin, plus a self loop. Ordered by
    target, then self loop first, then neighbours by increasing distance. ``edge_attr`` = the
    source's origin in the target's frame, plus ``(cos, sin)`` of the source's heading in the
    target's frame with ``edge_heading``. The search is a KD-tree (``scipy.spatial.cKDTree``)
    or ``torch_cluster.knn`` when importable: O(N log N), no dense N x N.

Empty scenes (``N = 0``) are valid: a ``Data`` with 0 nodes, 0 edges and correctly shaped
empty tensors; models return empty outputs for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import Batch, Data

from lasil_pyg.features import LIGHT_GREEN, VEHICLE_TYPES, FeatureLayout

try:  # optional GPU neighbour search
    import torch_cluster  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - depends on the environment
    torch_cluster = None

_DEGENERATE_DEST_M = 1.0
_MIN_DISPLACEMENT_M = 0.05


@dataclass
class SceneConfig:
    """How scenes are built (sizes must match the feature layout a model was trained with).

    Args:
        n_past: past positions P (current included), 0.4 s apart.
        n_future: future target positions F.
        n_waypoints: route waypoints W ahead of the current position.
        waypoint_spacing: metres between waypoints along the route.
        radius: neighbour search radius (m).
        max_neighbors: at most this many other agents per receiving agent.
        self_loop: add the edge i -> i.
        origin_noise_std: std (m) of the Gaussian noise added to the frame origin.
        edge_heading: append (cos, sin) of the relative heading to ``edge_attr``.
    """

    n_past: int = 10
    n_future: int = 10
    n_waypoints: int = 30
    waypoint_spacing: float = 3.0
    radius: float = 20.0
    max_neighbors: int = 6
    self_loop: bool = True
    origin_noise_std: float = 0.0
    edge_heading: bool = False

    def __post_init__(self) -> None:
        for name in ("n_past", "n_future", "n_waypoints"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SceneConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_past < 2:
            raise ValueError(f"SceneConfig.n_past must be >= 2, got {self.n_past}")
        if not self.waypoint_spacing > 0:
            raise ValueError(f"SceneConfig.waypoint_spacing must be > 0, got "
                             f"{self.waypoint_spacing}")
        if not (self.radius >= 0 and math.isfinite(self.radius)):
            raise ValueError(f"SceneConfig.radius must be finite and >= 0, got {self.radius}")
        if int(self.max_neighbors) < 0:
            raise ValueError(f"SceneConfig.max_neighbors must be >= 0, got {self.max_neighbors}")
        if not (self.origin_noise_std >= 0 and math.isfinite(self.origin_noise_std)):
            raise ValueError(f"SceneConfig.origin_noise_std must be finite and >= 0, got "
                             f"{self.origin_noise_std}")

    @property
    def layout(self) -> FeatureLayout:
        return FeatureLayout(n_past=self.n_past, n_future=self.n_future,
                             n_waypoints=self.n_waypoints, edge_heading=self.edge_heading)


# ---------------------------------------------------------------------------- frames
def _rot(heading: Tensor) -> tuple[Tensor, Tensor]:
    return heading[..., 0], heading[..., 1]


def _expand(t: Tensor, xy: Tensor) -> Tensor:
    """[N, 2] per-agent tensor -> broadcastable against xy [N, 2], [N, K, 2] or [S, N, K, 2]."""
    if xy.dim() == 2:
        return t
    return t.unsqueeze(-2)


def world_to_frame(xy: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """World points -> agent frames: ``R^T (p - o)``.

    Args:
        xy: [N, 2], [N, K, 2] or [S, N, K, 2] world points (agent n in dim -3 / -2).
        origin: [N, 2] frame origins. heading: [N, 2] (cos, sin) of the frame x-axis.
    """
    xy, origin, heading = (torch.as_tensor(a) for a in (xy, origin, heading))
    o, h = _expand(origin, xy), _expand(heading, xy)
    d = xy - o
    c, s = _rot(h)
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def frame_to_world(xy: Tensor, origin: Tensor, heading: Tensor) -> Tensor:
    """Agent-frame points -> world: ``o + R p`` (shapes as in :func:`world_to_frame`)."""
    xy, origin, heading = (torch.as_tensor(a) for a in (xy, origin, heading))
    o, h = _expand(origin, xy), _expand(heading, xy)
    c, s = _rot(h)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]],
                       dim=-1) + o


def _headings(origin: Tensor, dest: Tensor, past: Tensor, past_mask: Tensor) -> Tensor:
    """[N, 2] unit heading towards ``dest``; degenerate cases documented in the module."""
    d = dest - origin
    norm = d.norm(dim=-1, keepdim=True)
    to_dest = d / norm.clamp_min(1e-9)
    # fallback: current minus the most recent earlier valid point at least 5 cm away
    disp = past[:, -1:, :] - past[:, :-1, :]  # [N, P-1, 2]
    dn = disp.norm(dim=-1)
    ok = past_mask[:, :-1] & (dn >= _MIN_DISPLACEMENT_M)
    rank = torch.where(ok, torch.arange(ok.shape[1], device=ok.device), -1)
    best = rank.argmax(dim=1) if ok.shape[1] else torch.zeros(len(d), dtype=torch.long)
    has = ok.any(dim=1, keepdim=True)
    pick = disp[torch.arange(len(d), device=d.device), best]
    pick = pick / pick.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    unit_x = torch.zeros_like(d)
    unit_x[:, 0] = 1.0
    fallback = torch.where(has, pick, unit_x)
    return torch.where(norm > _DEGENERATE_DEST_M, to_dest, fallback)


# ------------------------------------------------------------------ neighbour search
def _kdtree_candidates(pos: np.ndarray, batch: np.ndarray | None, k: int, radius: float):
    """KD-tree k-nearest within radius -> (idx [N, k] with -1 = none, dist [N, k])."""
    from scipy.spatial import cKDTree

    pos = pos.astype(np.float64)
    if batch is not None and len(pos):
        # separate the scenes by shifting each one far along x (one tree, one query)
        span = float(pos[:, 0].max() - pos[:, 0].min()) + 4.0 * radius + 10.0
        pos = pos.copy()
        pos[:, 0] += batch.astype(np.float64) * span
    n = len(pos)
    k = min(k, n)
    if n == 0 or k == 0:
        return np.zeros((n, 0), np.int64), np.zeros((n, 0))
    dist, idx = cKDTree(pos).query(pos, k=k, distance_upper_bound=radius * (1 + 1e-9) + 1e-9)
    dist, idx = dist.reshape(n, k), idx.reshape(n, k).astype(np.int64)
    idx[idx >= n] = -1
    return idx, dist


def _cluster_candidates(pos: Tensor, batch: Tensor | None, k: int):
    """torch_cluster.knn -> padded (idx [N, k] with -1, dist [N, k]) sorted by distance."""
    n = pos.shape[0]
    k = min(k, n)
    if n == 0 or k == 0:
        return (torch.zeros((n, 0), dtype=torch.long, device=pos.device),
                torch.zeros((n, 0), dtype=pos.dtype, device=pos.device))
    row, col = torch_cluster.knn(pos, pos, k, batch, batch)  # row: query (target), col: source
    dist = (pos[row] - pos[col]).norm(dim=-1)
    order = torch.argsort(dist, stable=True)
    order = order[torch.argsort(row[order], stable=True)]
    row, col, dist = row[order], col[order], dist[order]
    counts = torch.bincount(row, minlength=n)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(len(row), device=pos.device) - start[row]
    idx = torch.full((n, k), -1, dtype=torch.long, device=pos.device)
    dd = torch.full((n, k), float("inf"), dtype=pos.dtype, device=pos.device)
    idx[row, rank] = col
    dd[row, rank] = dist
    return idx, dd


def neighbour_graph(origin: Tensor, radius: float = 20.0, max_neighbors: int = 6,
                    self_loop: bool = True, batch: Tensor | None = None) -> Tensor:
    """Directed k-nearest-within-radius graph over agents (see the module docstring).

    Args:
        origin: [N, 2] positions (frame origins).
        radius: keep neighbours at distance <= radius (m).
        max_neighbors: at most this many other agents per target.
        self_loop: add i -> i (first among i's incoming edges).
        batch: [N] scene index per agent; agents of different scenes are never linked.

    Returns:
        edge_index [2, E] long on ``origin``'s device, row 0 = source j, row 1 = target i,
        sorted by target, then self loop, then increasing distance (ties: KD-tree order).
    """
    origin = torch.as_tensor(origin)
    device = origin.device
    n = origin.shape[0]
    k = int(max_neighbors) + 1  # + the agent itself
    if torch_cluster is not None:
        idx, dist = _cluster_candidates(origin.detach().float(), batch, k)
        idx_t, dist_t = idx, dist
    else:
        b = None if batch is None else batch.detach().cpu().numpy()
        i_np, d_np = _kdtree_candidates(origin.detach().cpu().numpy(), b, k, float(radius))
        idx_t = torch.from_numpy(i_np).to(device)
        dist_t = torch.from_numpy(d_np).to(device)
    targets = torch.arange(n, device=device).unsqueeze(1).expand_as(idx_t)
    keep = (idx_t >= 0) & (idx_t != targets) & (dist_t <= radius)
    keep &= torch.cumsum(keep.long(), dim=1) <= int(max_neighbors)
    src, dst = idx_t[keep], targets[keep]  # row-major: grouped by target, by distance
    if self_loop:
        loops = torch.arange(n, device=device)
        src = torch.cat([loops.unsqueeze(1), idx_t.masked_fill(~keep, -1)], dim=1)
        dst = torch.cat([loops.unsqueeze(1), targets], dim=1)
        m = src >= 0
        src, dst = src[m], dst[m]
    return torch.stack([src, dst]).long()


def _edge_attr(origin: Tensor, heading: Tensor, edge_index: Tensor, with_heading: bool) -> Tensor:
    src, dst = edge_index
    rel = world_to_frame(origin[src], origin[dst], heading[dst])
    if not with_heading:
        return rel
    cd, sd = _rot(heading[dst])
    cs, ss = _rot(heading[src])
    return torch.cat([rel, torch.stack([cd * cs + sd * ss, cd * ss - sd * cs], dim=-1)], dim=-1)


# ------------------------------------------------------------------------- building
def _as(x, dtype, device) -> Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x).to(device, dtype)


def _light_block(state: Tensor) -> Tensor:
    """[N, 4] LightSchedule.state -> [N, 6] (one-hot none/red/green + three times)."""
    code = state[:, 0].round().long().clamp(0, LIGHT_GREEN)
    onehot = torch.nn.functional.one_hot(code, 3).to(state.dtype)
    return torch.cat([onehot, state[:, 1:4]], dim=1)


def _check(name: str, t: Tensor, shape: tuple) -> None:
    if t.dim() != len(shape) or any(s is not None and a != s for a, s in zip(t.shape, shape)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"build_scene: {name} has shape {list(t.shape)}, expected {want}")


def _frame_features(*, past_w, past_mask, vtype, dest_w, wp_w, wp_width, light6, fut_w, fut_mask,
                    origin, heading, edge_index, edge_heading) -> dict[str, Tensor]:
    """Every frame-dependent feature from world-frame arrays (shared by build and reframe)."""
    n = past_w.shape[0]
    past = world_to_frame(past_w, origin, heading) * past_mask.unsqueeze(-1)
    fut = world_to_frame(fut_w, origin, heading) * fut_mask.unsqueeze(-1)
    wp = world_to_frame(wp_w, origin, heading)
    dest = world_to_frame(dest_w, origin, heading)
    onehot = torch.nn.functional.one_hot(vtype, len(VEHICLE_TYPES)).to(past.dtype)
    wpf = torch.cat([wp, wp_width.unsqueeze(-1)], dim=-1).reshape(n, 3 * wp.shape[1])
    ctx = torch.cat([onehot, wpf, light6, dest], dim=1)
    return dict(past=past.float(), ctx=ctx.float(), future=fut.float(),
                edge_attr=_edge_attr(origin, heading, edge_index, edge_heading).float())


def build_scene(past_world, past_mask, vtype, dest_world, waypoints_world, waypoint_width,
                light_state, cfg: SceneConfig, future_world=None, future_mask=None, agent=None,
                generator: torch.Generator | None = None) -> Data:
    """Build one scene graph from world-frame arrays (numpy or torch), vectorised over agents.

    Args:
        past_world: [N, P, 2] past positions (oldest first, last = current), m.
        past_mask: [N, P] bool, True where observed; the current step must be observed.
        vtype: [N] int vehicle type codes (``features.VEHICLE_TYPES``).
        dest_world: [N, 2] destination (end of the route).
        waypoints_world: [N, W, 2] route points ahead, ordered along the route.
        waypoint_width: [N, W] road width at each waypoint (m).
        light_state: [N, 4] :meth:`LightSchedule.state` of the road each agent is on.
        cfg: sizes, graph and origin-noise settings.
        future_world: [N, F, 2] targets (experts) or None (zeros, mask False).
        future_mask: [N, F] bool; default all True when ``future_world`` is given.
        agent: [N] vehicle indices (default ``arange(N)``).
        generator: torch generator for the origin noise (on the inputs' device).

    Returns:
        ``Data`` with the attributes of :mod:`lasil_pyg.features`, float32, on the inputs'
        device (CPU for numpy inputs). Frames are computed in float64.
    """
    device = past_world.device if isinstance(past_world, Tensor) else torch.device("cpu")
    f64 = torch.float64
    past_w = _as(past_world, f64, device)
    n = past_w.shape[0]
    P, F, W = cfg.n_past, cfg.n_future, cfg.n_waypoints
    _check("past_world", past_w, (None, P, 2))
    pmask = _as(past_mask, torch.bool, device)
    _check("past_mask", pmask, (n, P))
    vt = _as(vtype, torch.long, device).reshape(-1)
    _check("vtype", vt, (n,))
    if n and (vt.min() < 0 or vt.max() >= len(VEHICLE_TYPES)):
        raise ValueError(f"build_scene: vtype outside 0..{len(VEHICLE_TYPES) - 1}")
    dest_w = _as(dest_world, f64, device)
    _check("dest_world", dest_w, (n, 2))
    wp_w = _as(waypoints_world, f64, device)
    _check("waypoints_world", wp_w, (n, W, 2))
    wp_width = _as(waypoint_width, f64, device)
    _check("waypoint_width", wp_width, (n, W))
    light = _as(light_state, f64, device)
    _check("light_state", light, (n, 4))
    if future_world is None:
        fut_w = torch.zeros(n, F, 2, dtype=f64, device=device)
        fmask = torch.zeros(n, F, dtype=torch.bool, device=device)
    else:
        fut_w = _as(future_world, f64, device)
        _check("future_world", fut_w, (n, F, 2))
        fmask = (torch.ones(n, F, dtype=torch.bool, device=device) if future_mask is None
                 else _as(future_mask, torch.bool, device))
        _check("future_mask", fmask, (n, F))
    agent_t = (torch.arange(n, device=device) if agent is None
               else _as(agent, torch.long, device).reshape(-1))
    _check("agent", agent_t, (n,))
    if n and not bool(pmask[:, -1].all()):
        bad = torch.nonzero(~pmask[:, -1]).flatten()[:5].tolist()
        raise ValueError(f"build_scene: past_mask[:, -1] is False for agents {bad} (rows); "
                         "the current position must be observed")
    past_w = torch.where(pmask.unsqueeze(-1), past_w, past_w[:, -1:, :])  # ignore masked junk
    fut_w = torch.where(fmask.unsqueeze(-1), fut_w, torch.zeros_like(fut_w))
    for name, t in (("past_world", past_w), ("dest_world", dest_w), ("waypoints_world", wp_w),
                    ("waypoint_width", wp_width), ("light_state", light),
                    ("future_world", fut_w)):
        # a float64 sum is finite iff every entry is (barring overflow of absurd values,
        # which the exact test below then clears): one reduction, no [N, ...] bool tensor
        if not bool(torch.isfinite(t.sum())) and not bool(torch.isfinite(t).all()):
            raise ValueError(f"build_scene: {name} contains NaN or inf")

    origin = past_w[:, -1].clone()
    if cfg.origin_noise_std > 0 and n:
        noise = torch.randn(n, 2, generator=generator, device=device, dtype=torch.float32)
        origin = origin + cfg.origin_noise_std * noise.to(f64)
    heading = _headings(origin, dest_w, past_w, pmask)
    edge_index = neighbour_graph(origin, cfg.radius, cfg.max_neighbors, cfg.self_loop)
    feats = _frame_features(past_w=past_w, past_mask=pmask, vtype=vt, dest_w=dest_w, wp_w=wp_w,
                            wp_width=wp_width, light6=_light_block(light), fut_w=fut_w,
                            fut_mask=fmask, origin=origin, heading=heading,
                            edge_index=edge_index, edge_heading=cfg.edge_heading)
    return Data(past=feats["past"], past_mask=pmask, ctx=feats["ctx"], future=feats["future"],
                future_mask=fmask, origin=origin.float(), heading=heading.float(), agent=agent_t,
                vtype=vt, edge_index=edge_index, edge_attr=feats["edge_attr"], num_nodes=n)


def scene_from_period(period, step: int, cfg: SceneConfig, generator: torch.Generator | None = None,
                      agents=None, crop: tuple[float, float, float, float] | None = None) -> Data:
    """The expert scene of a prepared period at ``step``.

    Args:
        period: a :class:`~lasil_pyg.data.cache.PeriodData`.
        step: cache step (period time ``step * period.dt``).
        cfg: scene settings.
        generator: torch generator for the origin noise.
        agents: vehicle indices to include (all must be active at ``step``); default all active.
        crop: ``(xmin, ymin, xmax, ymax)``: keep agents whose current position is inside.

    The light state is that of the route edge at the agent's current route point
    (``period.waypoints``'s edge), falling back to the matched edge when that is -1.
    """
    step = int(step)
    if not 0 <= step < period.n_total_steps:
        raise ValueError(f"scene_from_period: step {step} outside [0, {period.n_total_steps}) "
                         f"of period {period.period_id!r}")
    if agents is None:
        veh = period.active_at(step)
    else:
        veh = np.asarray(agents, dtype=np.int64).reshape(-1)
        if len(veh) and (veh.min() < 0 or veh.max() >= period.n_vehicles):
            raise ValueError(f"scene_from_period: agents outside 0..{period.n_vehicles - 1}")
        active = (period.first_step[veh] <= step) & (step <= period.last_step[veh])
        if not active.all():
            raise ValueError(f"scene_from_period: agents {veh[~active][:5].tolist()} are not "
                             f"observed at step {step} of period {period.period_id!r}")
    cur_idx, _ = period.point_index(veh, np.array([step]))
    cur_idx = cur_idx[:, 0]
    if crop is not None:
        xmin, ymin, xmax, ymax = crop
        p = period.pos[cur_idx]
        inside = (p[:, 0] >= xmin) & (p[:, 0] <= xmax) & (p[:, 1] >= ymin) & (p[:, 1] <= ymax)
        veh, cur_idx = veh[inside], cur_idx[inside]
    past, pmask, fut, fmask = period.window(veh, step, cfg.n_past, cfg.n_future)
    wp, width, route_edge = period.waypoints(veh, period.prog[cur_idx], cfg.n_waypoints,
                                             cfg.waypoint_spacing)
    edge = np.where(route_edge >= 0, route_edge, period.edge[cur_idx])
    light = period.lights.state(edge, step * period.dt)
    return build_scene(past, pmask, period.vtype[veh], period.destination[veh], wp, width, light,
                       cfg, future_world=fut, future_mask=fmask, agent=veh, generator=generator)


def reframe(batch: Data | Batch, origin_noise_std: float, generator: torch.Generator | None = None,
            past: Tensor | None = None, recentre: bool = True) -> Data | Batch:
    """A copy of ``batch`` with fresh frame origins (current position + new noise).

    The recorded current position is recovered as ``origin + R * batch.past[:, -1]``. With a
    replacement ``past`` [N, P, 2] (given in the OLD frames, e.g. a VAE-augmented one) and
    ``recentre`` (default), the new origin is the *augmented* current position (its last
    point) plus noise: the vehicle itself is displaced, and the recorded future, waypoints
    and destination are the targets and context seen from there (LASIL's "perturbed state,
    expert future" examples). With ``recentre=False`` the origin stays at the recorded
    current position and only the history is replaced. Every position feature (past,
    waypoints, destination, future, ``edge_attr`` from the new origins of both ends) is
    recomputed in the new frames; the heading again points to the destination.
    ``edge_index`` is kept.
    """
    out = batch.clone()
    n = batch.past.shape[0]
    if n == 0:
        return out
    f64 = torch.float64
    o_old, h_old = batch.origin.to(f64), batch.heading.to(f64)
    pmask, fmask = batch.past_mask, batch.future_mask
    true_past_w = frame_to_world(batch.past.to(f64), o_old, h_old)
    cur_w = true_past_w[:, -1]
    past_w = true_past_w if past is None else frame_to_world(past.detach().to(f64), o_old, h_old)
    past_w = torch.where(pmask.unsqueeze(-1), past_w, past_w[:, -1:, :])
    true_past_w = torch.where(pmask.unsqueeze(-1), true_past_w, cur_w.unsqueeze(1))
    W = (batch.ctx.shape[1] - len(VEHICLE_TYPES) - 8) // 3
    lay = FeatureLayout(n_past=batch.past.shape[1], n_future=batch.future.shape[1], n_waypoints=W)
    sl = lay.ctx_slices
    wpf = batch.ctx[:, sl["waypoints"]].to(f64).reshape(n, W, 3)
    wp_w = frame_to_world(wpf[..., :2], o_old, h_old)
    dest_w = frame_to_world(batch.ctx[:, sl["destination"]].to(f64), o_old, h_old)
    fut_w = frame_to_world(batch.future.to(f64), o_old, h_old)

    moved = past is not None and recentre
    origin = (past_w[:, -1] if moved else cur_w).clone()
    if origin_noise_std > 0:
        noise = torch.randn(n, 2, generator=generator, device=origin.device, dtype=torch.float32)
        origin = origin + float(origin_noise_std) * noise.to(f64)
    heading = _headings(origin, dest_w, past_w if moved else true_past_w, pmask)
    feats = _frame_features(past_w=past_w, past_mask=pmask, vtype=batch.vtype, dest_w=dest_w,
                            wp_w=wp_w, wp_width=wpf[..., 2], light6=batch.ctx[:, sl["light"]]
                            .to(f64), fut_w=fut_w, fut_mask=fmask, origin=origin,
                            heading=heading, edge_index=batch.edge_index,
                            edge_heading=batch.edge_attr.shape[-1] == 4)
    # keep the one-hot type and light columns bit-exact
    feats["ctx"][:, sl["type"]] = batch.ctx[:, sl["type"]]
    feats["ctx"][:, sl["light"]] = batch.ctx[:, sl["light"]]
    out.past, out.ctx, out.future = feats["past"], feats["ctx"], feats["future"]
    out.edge_attr = feats["edge_attr"]
    out.origin, out.heading = origin.float(), heading.float()
    return out
