"""The scene builder's and route gathers' speed-ups compute what the replaced forms computed.

Each reference below is the implementation the optimised function replaced, kept verbatim
(only renamed, and long signatures re-wrapped); the tests compare them on random inputs
(ties, NaN in masked entries, several replicas, N = 0 and N = 1) bit for bit: every field of
the scene ``Data`` (values as raw bits, dtypes, shapes, strides, edge order) and every gather.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor
from torch_geometric.data import Batch, Data

from lasil_pyg.constants import LIGHT_GREEN, LIGHT_NONE, LIGHT_RED, VEHICLE_TYPES
from lasil_pyg.scene import SceneConfig, build_scene, reframe
from lasil_pyg.scene import graph as _graph
from lasil_pyg.scene.frames import _rot, frame_to_world, world_to_frame
from lasil_pyg.scene.gathers import RouteArrays, as_tensor, light_block, light_state
from lasil_pyg.scene.layout import FeatureLayout

_MIN_DISPLACEMENT_M = 0.05
_DEGENERATE_DEST_M = 1.0


# ------------------------------------------------------------ references (verbatim)
def _as(x, dtype, device) -> Tensor:
    return as_tensor(x).to(device, dtype)


def _check(name: str, t: Tensor, shape: tuple) -> None:
    if t.dim() != len(shape) or any(s is not None and a != s for a, s in zip(t.shape, shape)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"build_scene: {name} has shape {list(t.shape)}, expected {want}")


def _headings_reference(origin: Tensor, dest: Tensor, past: Tensor, past_mask: Tensor) -> Tensor:
    """[N, 2] unit heading towards ``dest``; degenerate cases documented in the module."""
    d = dest - origin
    norm = d.norm(dim=-1, keepdim=True)
    to_dest = d / norm.clamp_min(1e-9)
    # fallback: current minus the most recent earlier valid point at least 5 cm away
    disp = past[:, -1:, :] - past[:, :-1, :]  # [N, P-1, 2]
    dn = disp.norm(dim=-1)
    ok = past_mask[:, :-1] & (dn >= _MIN_DISPLACEMENT_M)
    rank = torch.where(ok, torch.arange(ok.shape[1], device=ok.device), -1)
    # max(dim).indices = argmax's first greatest index, much cheaper on CPU
    best = (rank.max(dim=1).indices if ok.shape[1]
            else torch.zeros(len(d), dtype=torch.long, device=d.device))
    has = ok.any(dim=1, keepdim=True)
    pick = disp[torch.arange(len(d), device=d.device), best]
    pick = pick / pick.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    unit_x = torch.zeros_like(d)
    unit_x[:, 0] = 1.0
    fallback = torch.where(has, pick, unit_x)
    return torch.where(norm > _DEGENERATE_DEST_M, to_dest, fallback)


def _edge_features_reference(origin: Tensor, heading: Tensor, edge_index: Tensor, with_heading: bool
                  ) -> Tensor:
    """[E, D_e] ``edge_attr``: the source origin in the target frame (+ relative heading)."""
    src, dst = edge_index
    rel = world_to_frame(origin[src], origin[dst], heading[dst])
    if not with_heading:
        return rel
    cd, sd = _rot(heading[dst])
    cs, ss = _rot(heading[src])
    return torch.cat([rel, torch.stack([cd * cs + sd * ss, cd * ss - sd * cs], dim=-1)], dim=-1)


def _neighbour_graph_reference(origin: Tensor, radius: float = 20.0, max_neighbors: int = 6,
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
        sorted by target, then self loop, then increasing distance (ties: by source index;
        the rule of ``brute_force`` in tests/test_neighbour_kernel.py, which replaced the
        KD-tree's own tie order when the compiled grid search came, issue 14).
    """
    origin = torch.as_tensor(origin)
    device = origin.device
    n = origin.shape[0]
    k = int(max_neighbors) + 1  # + the agent itself
    if _graph.torch_cluster is None:
        from test_neighbour_kernel import brute_force

        b = None if batch is None else batch.detach().cpu().numpy()
        return torch.from_numpy(brute_force(origin.detach().cpu().numpy(), b, float(radius),
                                            int(max_neighbors), self_loop)).to(device)
    idx_t, dist_t = _graph._cluster_candidates(origin.detach().float(), batch, k)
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


def _frame_features_reference(*, layout: FeatureLayout, past_w, past_mask, vtype, dest_w, wp_w,
                              wp_width,
                    light6, fut_w, fut_mask, origin, heading, edge_index) -> dict[str, Tensor]:
    """Every frame-dependent feature from world-frame arrays (shared by build and reframe)."""
    P, F = past_w.shape[1], fut_w.shape[1]
    # one transform of every point (past, future, waypoints, destination)
    pts = world_to_frame(torch.cat([past_w, fut_w, wp_w, dest_w.unsqueeze(1)], dim=1),
                         origin, heading)
    past = pts[:, :P] * past_mask.unsqueeze(-1)
    fut = pts[:, P:P + F] * fut_mask.unsqueeze(-1)
    wp, dest = pts[:, P + F:-1], pts[:, -1]
    onehot = torch.nn.functional.one_hot(vtype, layout.n_types).to(past.dtype)
    ctx = layout.pack_ctx(type=onehot, waypoints=torch.cat([wp, wp_width.unsqueeze(-1)], -1),
                          light=light6.to(past.dtype), destination=dest)
    return dict(past=past.float(), ctx=ctx.float(), future=fut.float(),
                edge_attr=_edge_features_reference(origin, heading, edge_index,
                                               layout.edge_heading).float())


def _build_scene_reference(past_world, past_mask, vtype, dest_world, waypoints_world,
                           waypoint_width,
                light_state, cfg: SceneConfig, future_world=None, future_mask=None, agent=None,
                generator=None, batch: Tensor | None = None) -> Data:
    """Build one scene graph from world-frame arrays (numpy or torch), vectorised over agents.

    Args:
        past_world: [N, P, 2] past positions (oldest first, last = current), m.
        past_mask: [N, P] bool, True where observed; the current step must be observed.
        vtype: [N] int vehicle type codes (``constants.VEHICLE_TYPES``).
        dest_world: [N, 2] destination (end of the route).
        waypoints_world: [N, W, 2] route points ahead, ordered along the route.
        waypoint_width: [N, W] road width at each waypoint (m).
        light_state: [N, 4] :meth:`LightSchedule.state` of the road each agent is on.
        cfg: sizes, graph and origin-noise settings.
        future_world: [N, F, 2] targets (experts) or None (zeros, mask False).
        future_mask: [N, F] bool; default all True when ``future_world`` is given.
        agent: [N] vehicle indices (default ``arange(N)``).
        generator: torch generator for the origin noise (on the inputs' device), or, for
            a scene of several independent groups (``batch``), a list of ``(generator, lo,
            hi)``: rows ``lo:hi`` draw their noise from that group's generator.
        batch: [N] long group of each agent (e.g. the simulator's replicas); agents of
            different groups are never linked.

    Returns:
        ``Data`` with the attributes of :mod:`lasil_pyg.scene.layout`, float32, on the inputs'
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
    named = (("past_world", past_w), ("dest_world", dest_w), ("waypoints_world", wp_w),
             ("waypoint_width", wp_width), ("light_state", light), ("future_world", fut_w))
    # a float64 sum is finite iff every entry is (barring overflow of absurd values, which
    # the exact test then clears): one reduction per input and one test for all of them
    if not bool(torch.isfinite(torch.stack([t.sum() for _, t in named]).sum())):
        for name, t in named:
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"build_scene: {name} contains NaN or inf")

    origin = past_w[:, -1].clone()
    if cfg.origin_noise_std > 0 and n:
        groups = generator if isinstance(generator, list) else [(generator, 0, n)]
        noise = torch.cat([torch.randn(hi - lo, 2, generator=g, device=device,
                                       dtype=torch.float32) for g, lo, hi in groups])
        origin = origin + cfg.origin_noise_std * noise.to(f64)
    heading = _headings_reference(origin, dest_w, past_w, pmask)
    edge_index = _neighbour_graph_reference(origin, cfg.radius, cfg.max_neighbors, cfg.self_loop,
                                        batch=batch)
    feats = _frame_features_reference(layout=cfg.layout, past_w=past_w, past_mask=pmask, vtype=vt,
                            dest_w=dest_w, wp_w=wp_w, wp_width=wp_width,
                            light6=light_block(light), fut_w=fut_w, fut_mask=fmask,
                            origin=origin, heading=heading, edge_index=edge_index)
    return Data(past=feats["past"], past_mask=pmask, ctx=feats["ctx"], future=feats["future"],
                future_mask=fmask, origin=origin.float(), heading=heading.float(), agent=agent_t,
                vtype=vt, edge_index=edge_index, edge_attr=feats["edge_attr"], num_nodes=n)


def _reframe_reference(batch: Data | Batch, origin_noise_std: float,
                       generator: torch.Generator | None = None,
            past: Tensor | None = None, recentre: bool = True,
            layout: FeatureLayout | None = None) -> Data | Batch:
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
    ``edge_index`` is kept. ``layout``: the batch's feature layout (default: read from its
    tensors' shapes, :meth:`FeatureLayout.of_scene`).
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
    lay = FeatureLayout.of_scene(batch) if layout is None else layout
    blocks = lay.unpack_ctx(batch.ctx)
    wpf = blocks["waypoints"].to(f64)
    wp_w = frame_to_world(wpf[..., :2], o_old, h_old)
    dest_w = frame_to_world(blocks["destination"].to(f64), o_old, h_old)
    fut_w = frame_to_world(batch.future.to(f64), o_old, h_old)

    moved = past is not None and recentre
    origin = (past_w[:, -1] if moved else cur_w).clone()
    if origin_noise_std > 0:
        noise = torch.randn(n, 2, generator=generator, device=origin.device, dtype=torch.float32)
        origin = origin + float(origin_noise_std) * noise.to(f64)
    heading = _headings_reference(origin, dest_w, past_w if moved else true_past_w, pmask)
    feats = _frame_features_reference(layout=lay, past_w=past_w, past_mask=pmask, vtype=batch.vtype,
                            dest_w=dest_w, wp_w=wp_w, wp_width=wpf[..., 2],
                            light6=blocks["light"].to(f64), fut_w=fut_w, fut_mask=fmask,
                            origin=origin, heading=heading, edge_index=batch.edge_index)
    # keep the one-hot type and light columns bit-exact
    sl = lay.ctx_slices
    feats["ctx"][:, sl["type"]] = blocks["type"]
    feats["ctx"][:, sl["light"]] = blocks["light"]
    out.past, out.ctx, out.future = feats["past"], feats["ctx"], feats["future"]
    out.edge_attr = feats["edge_attr"]
    out.origin, out.heading = origin.float(), heading.float()
    return out


@dataclass
class _RouteArraysReference:
    """Ragged route polylines: row ``r`` is ``xy[start[r] : start[r] + length[r]]``."""

    xy: Tensor  # [M, 2] float32
    width: Tensor  # [M] float32
    edge: Tensor  # [M] integer edge index of each point
    start: Tensor  # [R] long
    length: Tensor  # [R] long (>= 1)

    def select(self, rows: Tensor) -> _RouteArraysReference:
        """A compact copy holding only ``rows`` (in that order): the simulator's window."""
        rows = rows.long()
        length = self.length[rows]
        start = torch.cumsum(length, 0) - length
        n = int(length.sum())
        ridx = (torch.repeat_interleave(self.start[rows] - start, length)
                + torch.arange(n, device=length.device))
        return _RouteArraysReference(self.xy.index_select(0, ridx).contiguous(),
                           self.width.index_select(0, ridx).contiguous(),
                           self.edge.index_select(0, ridx).long(), start, length)

    def to(self, device: torch.device | str) -> _RouteArraysReference:
        return _RouteArraysReference(*(t.to(device) for t in (self.xy, self.width, self.edge,
                                                                self.start,
                                                      self.length)))

    def index(self, rows: Tensor, prog: Tensor, k: Tensor) -> Tensor:
        """[N, K] flat point indices of route indices ``prog[:, None] + k[None, :]`` of
        ``rows`` [N], clamped to each route's ends."""
        return self._index(*self._rows(rows), prog, k)

    def _rows(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """(start [N], length [N]) of ``rows``."""
        return self.start.index_select(0, rows), self.length.index_select(0, rows)

    @staticmethod
    def _index(start: Tensor, length: Tensor, prog: Tensor, k: Tensor) -> Tensor:
        ri = torch.minimum((prog[:, None] + k[None, :]).clamp_min(0), length[:, None] - 1)
        return start[:, None] + ri

    def points(self, rows: Tensor, prog: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
        """Centre-line points ``[N, K, 2]`` and widths ``[N, K]`` at ``prog + k`` (clamped).

        ``index_select`` on flat indices: much cheaper than 2-D advanced indexing on CPU.
        """
        flat = self.index(rows, prog, k).flatten()
        n = rows.shape[0]
        return (self.xy.index_select(0, flat).view(n, -1, 2),
                self.width.index_select(0, flat).view(n, -1))

    def here(self, rows: Tensor, prog: Tensor) -> Tensor:
        """[N] flat index of the route point at ``prog`` (clamped to the route's end)."""
        start, length = self._rows(rows)
        return start + torch.minimum(prog, length - 1)

    def point_at(self, rows: Tensor, prog: Tensor) -> Tensor:
        """[N, 2] the route point at ``prog``."""
        return self.xy.index_select(0, self.here(rows, prog))

    def edge_at(self, rows: Tensor, prog: Tensor) -> Tensor:
        """[N] edge of the route point at ``prog`` (clamped)."""
        return self.edge.index_select(0, self.here(rows, prog)).long()

    def waypoints(self, rows: Tensor, prog: Tensor, n: int, stride: int
                  ) -> tuple[Tensor, Tensor, Tensor]:
        """The ``n`` waypoints ahead of route index ``prog`` [N] of ``rows`` [N].

        Waypoint ``k`` is ``(k + 1) * stride`` route points ahead, clamped to the route's end.
        Returns ``xy [N, n, 2]``, ``width [N, n]`` and ``edge [N]`` (the edge at ``prog``).
        """
        start, length = self._rows(rows)
        k = torch.arange(int(stride), (n + 1) * int(stride), int(stride), device=prog.device)
        flat = self._index(start, length, prog, k).flatten()
        here = start + torch.minimum(prog, length - 1)
        m = rows.shape[0]
        return (self.xy.index_select(0, flat).view(m, n, 2),
                self.width.index_select(0, flat).view(m, n),
                self.edge.index_select(0, here).long())

    def advance(self, rows: Tensor, prog: Tensor, pos: Tensor, moved: Tensor,
                route_ds: float, window: int) -> Tensor:
        """The route progress of ``rows`` [N] after moving to ``pos`` [N, 2].

        The rule (one for the cache's ``prog`` and the simulator): the nearest route point
        among the last progress ``prog`` [N] and the points ahead of it, at most
        ``ceil(moved / route_ds) + 3`` points ahead (``moved`` [N] = distance driven this step,
        m) and never more than ``window``. Bounding the search by the distance driven keeps
        the progress from jumping to a later part of the route that passes close by (a
        U-turn, a loop round a block); it never goes back. Ties: the nearer index.
        """
        start, length = self._rows(rows)
        k = torch.arange(0, int(window) + 1, device=prog.device)
        cand = torch.minimum(prog[:, None] + k[None, :], (length - 1)[:, None])
        pts = self.xy.index_select(0, (start[:, None] + cand).flatten()).view(*cand.shape, 2)
        # squared distance per axis, in place (the floats of (pts - pos)^2 summed over x, y)
        dx = (pts[..., 0] - pos[:, 0:1]).square_()
        d = dx.add_((pts[..., 1] - pos[:, 1:2]).square_())
        reach = torch.ceil(moved / float(route_ds)) + 3.0
        d.masked_fill_(~(k[None, :].to(d.dtype) <= reach[:, None]), math.inf)
        # min(dim).indices = argmin's first least index (NaN as least), much cheaper on CPU
        return cand.gather(1, d.min(dim=1, keepdim=True).indices).squeeze(1)

    def follow(self, pos: Tensor, point_row: Tensor, first: Tensor, prog0: Tensor,
               route_ds: float, window: int) -> Tensor:
        """Route progress of every point of recorded tracks, by :meth:`advance` step by step.

        Args:
            pos: [P, 2] points of all tracks, each track's points contiguous and in time order.
            point_row: [T] route row of each track. first: [T] index of its first point.
            prog0: [T] progress at each track's first point.
        Returns:
            [P] long progress: ``prog0`` at a track's first point, then each point advanced
            from the previous one with the distance between them as ``moved``, exactly as
            the simulator advances a vehicle that drives the recorded positions.
        """
        n_pts = torch.diff(torch.cat([first, first.new_tensor([pos.shape[0]])]))
        out = torch.empty(pos.shape[0], dtype=torch.long, device=pos.device)
        out[first] = prog0.long()
        prog = prog0.long().clone()
        for r in range(1, int(n_pts.max()) if len(n_pts) else 0):
            live = torch.nonzero(n_pts > r).squeeze(1)
            i = first[live] + r
            new, cur = pos[i], pos[i - 1]
            moved = (new - cur).norm(dim=1)
            prog[live] = self.advance(point_row[live], prog[live], new, moved, route_ds, window)
            out[i] = prog[live]
        return out

    def past_end(self, rows: Tensor, prog: Tensor, pos: Tensor) -> Tensor:
        """[N] bool: progress at the last route point and ``pos`` past it along the route's
        final direction (a one-point route has no direction: any position counts)."""
        length, start = self.length[rows], self.start[rows]
        at_end = prog >= length - 1
        last = self.xy[start + length - 1]
        prev = self.xy[start + (length - 2).clamp_min(0)]
        beyond = ((pos - last) * (last - prev)).sum(-1) > 0
        return at_end & (beyond | (length < 2))


def _light_state_reference(table: Tensor, edge: Tensor, t: float | Tensor) -> Tensor:
    """Light features of edges at period time ``t``.

    Args:
        table: [E, 3] the schedule: cycle (0 = no light), green start, green duration (s).
        edge: [N] edge indices; outside ``[0, E)`` (``-1`` = unknown edge) gives "no light".
        t: scalar or [N] period time (s).

    Returns:
        [N, 4] float32 (state code LIGHT_NONE/RED/GREEN, time since the last change, cycle
        length, green duration); the three times are 0 where there is no light.
    """
    edge = edge.long()
    n_edges = table.shape[0]
    if n_edges == 0:
        return torch.zeros(edge.shape[0], 4, device=edge.device)
    known = (edge >= 0) & (edge < n_edges)
    rows = table.index_select(0, edge.clamp(0, n_edges - 1))
    c = rows[:, 0] * known  # 0 (no light) for unknown edges; cycles are >= 0
    lit = c > 0
    if isinstance(t, Tensor):
        t = t.to(device=c.device, dtype=torch.float64)
    phase = torch.remainder(t - rows[:, 1], torch.where(lit, c, 1.0))
    gdur = rows[:, 2]
    green = phase < gdur
    since = torch.where(green, phase, phase - gdur)
    code = torch.where(lit, torch.where(green, float(LIGHT_GREEN), float(LIGHT_RED)),
                       float(LIGHT_NONE))
    on = lit.to(c.dtype)  # the times are 0 without a light (c is already)
    return torch.stack([code, since * on, c, gdur * on], dim=1).float()


# ------------------------------------------------------------------------ helpers
def _bits(t: Tensor) -> Tensor:
    """The raw bits of a tensor (floats compared as integers: -0.0 != 0.0, NaN == NaN)."""
    t = t.detach().contiguous()
    if t.is_floating_point():
        return t.view({8: torch.int64, 4: torch.int32, 2: torch.int16}[t.element_size()])
    return t


def assert_same(got, want, what=""):
    """Bit-equal tensors: dtype, shape, strides and every bit."""
    assert isinstance(got, Tensor) and isinstance(want, Tensor), what
    assert got.dtype == want.dtype, (what, got.dtype, want.dtype)
    assert got.shape == want.shape, (what, got.shape, want.shape)
    if got.numel():  # the layout too (strides of size-1 dims carry no meaning)
        strides = [(a, b) for a, b, m in zip(got.stride(), want.stride(), got.shape) if m > 1]
        assert all(a == b for a, b in strides), (what, got.stride(), want.stride())
    assert torch.equal(_bits(got), _bits(want)), what


def assert_same_data(got: Data, want: Data, what=""):
    assert sorted(got.keys()) == sorted(want.keys()), what
    assert got.num_nodes == want.num_nodes, what
    for key in want.keys():
        if isinstance(want[key], Tensor):
            assert_same(got[key], want[key], f"{what} {key}")
        else:
            assert got[key] == want[key], f"{what} {key}"


def _scene_inputs(g: torch.Generator, n: int, cfg: SceneConfig, trial: int):
    """Random build_scene inputs: coincident agents and grid ties, NaN in masked entries,
    degenerate headings (destination near, vehicles standing still), float32 and float64."""
    P, F, W = cfg.n_past, cfg.n_future, cfg.n_waypoints
    dt = torch.float32 if trial % 2 == 0 else torch.float64
    if trial % 3 == 0:  # a coarse grid: exact distance ties, coincident vehicles
        cur = torch.randint(0, 6, (n, 2), generator=g).to(dt) * 4.0
    else:
        cur = torch.rand(n, 2, generator=g, dtype=dt) * 150.0 + 2000.0
    steps = torch.randn(n, P, 2, generator=g, dtype=dt) * (0.02 if trial % 4 == 1 else 1.0)
    past = cur[:, None] - torch.flip(torch.cumsum(steps, 1), [1]) + steps[:, -1:]
    past[:, -1] = cur
    mask = torch.rand(n, P, generator=g) > 0.3
    mask[:, -1] = True
    past[~mask] = float("nan")  # junk in masked entries is ignored
    dest = cur + torch.randn(n, 2, generator=g, dtype=dt) * (0.8 if trial % 4 == 1 else 60.0)
    wp = cur[:, None] + torch.cumsum(torch.rand(n, W, 2, generator=g, dtype=dt), 1) * 3.0
    width = torch.rand(n, W, generator=g, dtype=dt) * 4.0
    light = torch.stack([torch.randint(0, 3, (n,), generator=g).to(dt),
                         torch.rand(n, generator=g, dtype=dt) * 40,
                         torch.full((n,), 90.0, dtype=dt), torch.full((n,), 45.0, dtype=dt)], 1)
    vtype = torch.randint(0, len(VEHICLE_TYPES), (n,), generator=g)
    fut = cur[:, None] + torch.randn(n, F, 2, generator=g, dtype=dt)
    fmask = torch.rand(n, F, generator=g) > 0.2
    fut[~fmask] = float("nan")
    return past, mask, vtype, dest, wp, width, light, fut, fmask


_CFGS = [SceneConfig(), SceneConfig(origin_noise_std=0.7, edge_heading=True),
         SceneConfig(n_past=2, n_future=1, n_waypoints=2, radius=7.0, max_neighbors=0,
                     self_loop=False),
         SceneConfig(n_past=5, n_future=3, n_waypoints=4, max_neighbors=12, origin_noise_std=0.3)]


def _both(fn_args: dict, seed: int):
    """build_scene and its reference on the same inputs with equally seeded generators."""
    out = []
    for fn in (build_scene, _build_scene_reference):
        kw = dict(fn_args)
        gen = kw.pop("generator", None)
        if isinstance(gen, list):
            kw["generator"] = [(torch.Generator().manual_seed(seed + i), lo, hi)
                               for i, (lo, hi) in enumerate(gen)]
        elif gen is not None:
            kw["generator"] = torch.Generator().manual_seed(seed)
        out.append(fn(**kw))
    return out


# -------------------------------------------------------------------------- scenes
@pytest.mark.parametrize("ci", range(len(_CFGS)))
def test_build_scene_bit_equal(ci):
    cfg = _CFGS[ci]
    g = torch.Generator().manual_seed(100 + ci)
    for trial in range(24):
        n = [0, 1, 2, 7, 60, 300][trial % 6]
        past, mask, vtype, dest, wp, width, light, fut, fmask = _scene_inputs(g, n, cfg, trial)
        args = dict(past_world=past, past_mask=mask, vtype=vtype, dest_world=dest,
                    waypoints_world=wp, waypoint_width=width, light_state=light, cfg=cfg,
                    generator=True)
        if trial % 3 == 1:  # expert form: future (masked), agents
            args.update(future_world=fut, future_mask=fmask, agent=torch.arange(n) * 3 + 1)
        elif trial % 3 == 2:  # future without mask, numpy inputs
            args.update(future_world=fut.nan_to_num(0.0).numpy(),
                        past_world=past.numpy(), waypoints_world=wp.numpy())
        got, want = _both(args, seed=trial)
        assert_same_data(got, want, f"cfg {ci} trial {trial} n {n}")


@pytest.mark.parametrize("ci", [0, 1, 3])
def test_build_scene_replicas_bit_equal(ci):
    """Several replicas (``batch``) with the per-group generator list: no edge between
    replicas, noise drawn group by group as before."""
    cfg = _CFGS[ci]
    g = torch.Generator().manual_seed(7 + ci)
    for trial in range(12):
        v = [1, 5, 80, 200][trial % 4]
        r = 1 + trial % 3
        one = _scene_inputs(g, v, cfg, trial)
        past, mask, vtype, dest, wp, width, light = (
            t.repeat(r, *([1] * (t.dim() - 1))) for t in one[:7])
        batch = torch.arange(r).repeat_interleave(v)
        groups = [(i * v, (i + 1) * v) for i in range(r)]
        args = dict(past_world=past, past_mask=mask, vtype=vtype, dest_world=dest,
                    waypoints_world=wp, waypoint_width=width, light_state=light, cfg=cfg,
                    generator=groups, batch=batch, agent=torch.arange(v).repeat(r))
        got, want = _both(args, seed=50 + trial)
        assert_same_data(got, want, f"cfg {ci} trial {trial}")
        if r > 1 and got.edge_index.numel():
            assert torch.equal(batch[got.edge_index[0]], batch[got.edge_index[1]])


def test_build_scene_errors_unchanged():
    cfg = SceneConfig()
    g = torch.Generator().manual_seed(3)
    inputs = _scene_inputs(g, 20, cfg, 1)
    names = ["past_world", "past_mask", "vtype", "dest_world", "waypoints_world",
             "waypoint_width", "light_state"]
    cases = []
    for bad in ("dest_world", "waypoints_world", "waypoint_width", "light_state", "past_world",
                "future_world"):
        args = dict(zip(names, (t.clone() for t in inputs[:7])), cfg=cfg)
        args["future_world"] = inputs[7].nan_to_num(0.0)
        t = args[bad]
        idx = (3, -1) if bad == "past_world" else 3  # a current position, always observed
        t[idx] = float("inf") if bad == "light_state" else float("nan")
        cases.append(args)
    args = dict(zip(names, (t.clone() for t in inputs[:7])), cfg=cfg)
    args["vtype"][2] = len(VEHICLE_TYPES)
    cases.append(args)
    args = dict(zip(names, (t.clone() for t in inputs[:7])), cfg=cfg)
    args["past_mask"][4, -1] = False
    cases.append(args)
    args = dict(zip(names, (t.clone() for t in inputs[:7])), cfg=cfg)
    args["waypoints_world"] = args["waypoints_world"][:, :3]
    cases.append(args)
    for args in cases:
        with pytest.raises(ValueError) as want:
            _build_scene_reference(**args)
        with pytest.raises(ValueError) as got:
            build_scene(**args)
        assert str(got.value) == str(want.value)
    # absurd but finite values: the float64 sums overflow, the exact test clears them
    args = dict(zip(names, (t.clone().double() for t in inputs[:7])), cfg=cfg)
    args["waypoints_world"][:, :, 0] = 1e308
    assert_same_data(build_scene(**args), _build_scene_reference(**args))


@pytest.mark.parametrize("ci", [0, 1])
def test_reframe_bit_equal(ci):
    cfg = _CFGS[ci]
    g = torch.Generator().manual_seed(21)
    scenes = []
    for trial, n in enumerate((5, 1, 40)):
        past, mask, vtype, dest, wp, width, light, fut, fmask = _scene_inputs(g, n, cfg, trial)
        scenes.append(build_scene(past, mask, vtype, dest, wp, width, light, cfg,
                                  future_world=fut, future_mask=fmask))
    batch = Batch.from_data_list(scenes)
    aug = batch.past + torch.randn(batch.past.shape, generator=g) * 0.3
    for kw in (dict(), dict(past=aug), dict(past=aug, recentre=False)):
        for std in (0.0, 0.5):
            got = reframe(batch, std, torch.Generator().manual_seed(1), **kw)
            want = _reframe_reference(batch, std, torch.Generator().manual_seed(1), **kw)
            for key in ("past", "ctx", "future", "edge_attr", "origin", "heading"):
                assert_same(got[key], want[key], f"{kw.keys()} {std} {key}")
    empty = Batch.from_data_list([scenes[0].subgraph(torch.zeros(0, dtype=torch.long))])
    assert_same(reframe(empty, 0.5).past, empty.past)


def test_headings_bit_equal():
    from lasil_pyg.scene.frames import _headings

    g = torch.Generator().manual_seed(4)
    for p in (2, 3, 10):
        for n in (0, 1, 300):
            past = torch.cumsum(torch.randn(n, p, 2, generator=g, dtype=torch.float64) * 0.05, 1)
            mask = torch.rand(n, p, generator=g) > 0.3
            mask[:, -1] = True
            origin = past[:, -1]
            # about half the destinations within 1 m (the displacement fallback)
            dest = origin + torch.randn(n, 2, generator=g, dtype=torch.float64) * 1.2
            if n:
                dest[0] = origin[0]  # zero distance
            assert_same(_headings(origin, dest, past, mask),
                        _headings_reference(origin, dest, past, mask))


@pytest.mark.parametrize("with_heading", [False, True])
def test_edge_features_bit_equal(with_heading):
    g = torch.Generator().manual_seed(9)
    for n in (0, 1, 50):
        origin = torch.rand(n, 2, generator=g, dtype=torch.float64) * 3000.0
        a = torch.rand(n, generator=g, dtype=torch.float64) * 6.3
        heading = torch.stack([a.cos(), a.sin()], -1)
        ei = _neighbour_graph_reference(origin, 900.0, 8, True)
        want = _edge_features_reference(origin, heading, ei, with_heading)
        assert_same(_graph.edge_features(origin, heading, ei, with_heading), want)
        assert_same(_graph.edge_features(origin, heading, ei, with_heading, dtype=torch.float32),
                    want.float())
        o = origin.clone().requires_grad_(True)  # autograd: the plain expression
        out = _graph.edge_features(o, heading, ei, with_heading)
        assert_same(out.detach(), want)


@pytest.mark.parametrize("max_nb", [0, 1, 6, 9])
def test_neighbour_graph_bit_equal(max_nb):
    """Every cap case of the edge selection (k = max_neighbors + 1, k < that for small N),
    grid ties, coincident vehicles, replicas, float32 and float64 origins."""
    if _graph.torch_cluster is not None:
        pytest.skip("torch_cluster installed: the KD-tree path does not run")
    g = torch.Generator().manual_seed(10 + max_nb)
    cfg = SceneConfig()
    for trial in range(40):
        n = (0, 1, 2, 5)[trial] if trial < 4 else int(torch.randint(6, 400, (1,), generator=g))
        origin = _scene_inputs(g, n, cfg, trial)[0][:, -1]
        reps = 1 + trial % 3
        origin = origin.repeat(reps, 1)
        batch = torch.arange(reps).repeat_interleave(n) if trial % 2 else None
        radius = (0.0, 4.0, 20.0, 1e4)[trial % 4]
        for loop in (False, True):
            assert_same(_graph.neighbour_graph(origin, radius, max_nb, loop, batch),
                        _neighbour_graph_reference(origin, radius, max_nb, loop, batch),
                        f"{trial} {loop}")


# -------------------------------------------------------------------------- gathers
def _random_routes(g, n_rows: int):
    """Ragged routes (one-point routes included), points on a coarse grid (exact distance
    ties), float32 like the period's arrays; both the new and the reference class."""
    lengths = torch.randint(1, 60, (n_rows,), generator=g)
    lengths[::7] = 1
    m = int(lengths.sum())
    xy = torch.cumsum(torch.randint(-2, 3, (m, 2), generator=g).float(), 0)
    width = torch.rand(m, generator=g) * 4.0
    edge = torch.randint(-1, 40, (m,), generator=g)
    start = torch.cumsum(lengths, 0) - lengths
    return (RouteArrays(xy, width, edge, start, lengths),
            _RouteArraysReference(xy, width, edge, start, lengths))


@pytest.mark.parametrize("n", [0, 1, 7, 500])
def test_route_gathers_bit_equal(n):
    g = torch.Generator().manual_seed(31 + n)
    new, ref = _random_routes(g, 120)
    for trial in range(6):
        rows = torch.randint(0, 120, (n,), generator=g)
        length = ref.length[rows]
        # progress inside the route, at its end, and (prog is clamped) beyond it
        prog = (torch.rand(n, generator=g) * (length + 3)).long()
        pos = new.xy[new.start[rows] + torch.minimum(prog, length - 1)]
        pos = pos + torch.randint(-2, 3, (n, 2), generator=g).float()  # ties on the grid
        moved = torch.rand(n, generator=g) * 6.0
        if n > 1:
            pos[0] = float("nan")
            moved[1] = float("nan")
        k = torch.arange(-4, 12) * (1 + trial % 3)
        if n:  # the reference's view(n, -1, 2) cannot size an empty result
            for a, b in zip(new.points(rows, prog, k), ref.points(rows, prog, k)):
                assert_same(a, b, "points")
        assert_same(new.index(rows, prog, k), ref.index(rows, prog, k), "index")
        for a, b in zip(new.waypoints(rows, prog, 5, 1 + trial), ref.waypoints(rows, prog, 5,
                                                                                1 + trial)):
            assert_same(a, b, "waypoints")
        for name in ("here", "point_at", "edge_at"):
            assert_same(getattr(new, name)(rows, prog), getattr(ref, name)(rows, prog), name)
        assert_same(new.past_end(rows, prog, pos), ref.past_end(rows, prog, pos), "past_end")
        for window in (0, 3, 20):
            assert_same(new.advance(rows, prog, pos, moved, 1.0 + trial % 2, window),
                        ref.advance(rows, prog, pos, moved, 1.0 + trial % 2, window), "advance")


def test_route_gathers_follow_changed_arrays():
    """Arrays changed in place or replaced, a compact selection, inference mode."""
    g = torch.Generator().manual_seed(2)
    new, ref = _random_routes(g, 30)
    rows = torch.arange(30)
    prog = torch.full((30,), 1000)
    assert_same(new.here(rows, prog), ref.here(rows, prog))
    new.length[3] = 1  # in place (the same tensor object)
    assert_same(new.here(rows, prog), ref.here(rows, prog))
    new.start, new.length = new.start.flip(0), new.length.flip(0)  # replaced
    ref.start, ref.length = new.start, new.length
    assert_same(new.here(rows, prog), ref.here(rows, prog))
    sel = torch.tensor([4, 0, 9])  # select: compact copies
    assert_same(new.select(sel).point_at(torch.arange(3), prog[:3]),
                ref.select(sel).point_at(torch.arange(3), prog[:3]))
    with torch.inference_mode():
        inf = RouteArrays(*(t.clone() for t in (new.xy, new.width, new.edge, new.start,
                                                new.length)))
        assert_same(inf.past_end(rows, prog, inf.xy[:30]), ref.past_end(rows, prog, ref.xy[:30]))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_light_state_bit_equal(dtype):
    g = torch.Generator().manual_seed(5)
    table = torch.stack([torch.where(torch.rand(40, generator=g) < 0.3, 0.0, 90.0),
                         torch.rand(40, generator=g) * 90, torch.rand(40, generator=g) * 60],
                        1).to(dtype)
    for n in (0, 1, 300):
        edge = torch.randint(-3, 45, (n,), generator=g)  # unknown edges both sides
        for t in (0.0, 12.4, 1e4 + 0.2, torch.rand(n, generator=g) * 500):
            assert_same(light_state(table, edge, t), _light_state_reference(table, edge, t))
        assert_same(light_state(table, edge.int(), 3.0),
                    _light_state_reference(table, edge.int(), 3.0))
    assert_same(light_state(table[:0], torch.arange(4), 1.0),
                _light_state_reference(table[:0], torch.arange(4), 1.0))
    state = light_state(table, torch.randint(-1, 40, (50,), generator=g), 7.0)
    out = torch.empty(50, 6)
    assert_same(light_block(state, out=out), light_block(state).float())


@pytest.mark.parametrize("ci", [0, 1])
def test_build_scene_with_autograd_inputs(ci):
    """Inputs that require grad: the same values, and gradients flow as before (the
    out-of-place path; the in-place one would break backward)."""
    cfg = _CFGS[ci]
    g = torch.Generator().manual_seed(77)
    past, mask, vtype, dest, wp, width, light, fut, fmask = _scene_inputs(g, 40, cfg, 1)
    grads, scenes = [], []
    for fn in (build_scene, _build_scene_reference):
        p = past.nan_to_num(0.0).double().requires_grad_(True)
        w = wp.double().requires_grad_(True)
        d = fn(p, mask, vtype, dest, w, width, light, cfg, future_world=fut, future_mask=fmask,
               generator=torch.Generator().manual_seed(3))
        (d.past.square().sum() + d.ctx.sum() + d.edge_attr.sum() + d.future.sum()).backward()
        grads.append((p.grad, w.grad))
        scenes.append(d)
    assert_same_data(scenes[0], scenes[1])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)
