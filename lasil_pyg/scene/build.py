"""Scene graphs: every vehicle present at one step, as a :class:`torch_geometric.data.Data`.

The attributes, shapes, units and context blocks are defined once, in
:mod:`lasil_pyg.scene.layout` (``FeatureLayout``, ``FEATURE_LAYOUT_VERSION``); this module
fills them (the context through ``FeatureLayout.pack_ctx``), the frames are
:mod:`lasil_pyg.scene.frames`, the neighbour graph :mod:`lasil_pyg.scene.graph` and the
period gathers of expert scenes :mod:`lasil_pyg.scene.gathers` (the simulator's too).
Scenes batch with :class:`torch_geometric.data.Batch` / :class:`torch_geometric.loader.DataLoader`.

Empty scenes (``N = 0``) are valid: a ``Data`` with 0 nodes, 0 edges and correctly shaped
empty tensors; models return empty outputs for them.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import Batch, Data

from lasil_pyg.constants import VEHICLE_TYPES
from lasil_pyg.scene import graph as _graph
from lasil_pyg.scene.frames import _headings, frame_to_world, world_to_frame
from lasil_pyg.scene.gathers import as_tensor, light_block, period_tensors, waypoint_stride
from lasil_pyg.scene.layout import FeatureLayout, SceneConfig


# ------------------------------------------------------------------------- building
def _as(x, dtype, device) -> Tensor:
    return as_tensor(x).to(device, dtype)


def _check(name: str, t: Tensor, shape: tuple) -> None:
    if t.dim() != len(shape) or any(s is not None and a != s for a, s in zip(t.shape, shape)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"build_scene: {name} has shape {list(t.shape)}, expected {want}")


def _frame_features(*, layout: FeatureLayout, past_w, past_mask, vtype, dest_w, wp_w, wp_width,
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
                edge_attr=_graph.edge_features(origin, heading, edge_index,
                                               layout.edge_heading).float())


def build_scene(past_world, past_mask, vtype, dest_world, waypoints_world, waypoint_width,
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
    heading = _headings(origin, dest_w, past_w, pmask)
    edge_index = _graph.neighbour_graph(origin, cfg.radius, cfg.max_neighbors, cfg.self_loop,
                                        batch=batch)
    feats = _frame_features(layout=cfg.layout, past_w=past_w, past_mask=pmask, vtype=vt,
                            dest_w=dest_w, wp_w=wp_w, wp_width=wp_width,
                            light6=light_block(light), fut_w=fut_w, fut_mask=fmask,
                            origin=origin, heading=heading, edge_index=edge_index)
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

    The gathers are those of the simulator (:mod:`lasil_pyg.scene.gathers`): history window,
    waypoints ahead of the cache's route progress, and the light state of the route edge at
    that progress, falling back to the matched edge when that is -1.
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
    pt = period_tensors(period)
    veh_t = as_tensor(np.ascontiguousarray(veh, dtype=np.int64))
    cur = pt.current_point(veh_t, step)
    if crop is not None:
        xmin, ymin, xmax, ymax = crop
        p = pt.pos[cur]
        inside = (p[:, 0] >= xmin) & (p[:, 0] <= xmax) & (p[:, 1] >= ymin) & (p[:, 1] <= ymax)
        veh_t, cur = veh_t[inside], cur[inside]
    past, pmask, fut, fmask = pt.window(veh_t, step, cfg.n_past, cfg.n_future)
    wp, width, route_edge = pt.routes.waypoints(
        veh_t, pt.prog[cur].long(), cfg.n_waypoints,
        waypoint_stride(cfg.waypoint_spacing, pt.route_ds))
    edge = torch.where(route_edge >= 0, route_edge, pt.edge[cur].long())
    light = pt.lights.state(edge, step * pt.dt)
    return build_scene(past, pmask, pt.vtype[veh_t], pt.destination(veh_t), wp, width, light,
                       cfg, future_world=fut, future_mask=fmask, agent=veh_t, generator=generator)


def reframe(batch: Data | Batch, origin_noise_std: float, generator: torch.Generator | None = None,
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
    heading = _headings(origin, dest_w, past_w if moved else true_past_w, pmask)
    feats = _frame_features(layout=lay, past_w=past_w, past_mask=pmask, vtype=batch.vtype,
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
