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
from lasil_pyg.scene.frames import _headings, _plain, frame_to_world
from lasil_pyg.scene.gathers import as_tensor, light_block, period_tensors, waypoint_stride
from lasil_pyg.scene.kernel import PURE_SCENE_ENV, scene_kernel  # noqa: F401 (re-exported)
from lasil_pyg.scene.layout import LIGHT_BLOCK, FeatureLayout, SceneConfig


# ------------------------------------------------------------------------- building
def _as(x, dtype, device) -> Tensor:
    return as_tensor(x).to(device, dtype)


def _check(name: str, t: Tensor, shape: tuple) -> None:
    if t.dim() != len(shape) or any(s is not None and a != s for a, s in zip(t.shape, shape)):
        want = "[" + ", ".join("?" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"build_scene: {name} has shape {list(t.shape)}, expected {want}")


def _planar(blocks: list[Tensor | int], n: int, device) -> Tensor:
    """[2, N, K] float64 x and y planes of world point blocks [N, K_i, 2] (any dtype),
    concatenated along K: one copy per block; an int block is that many zero columns."""
    widths = [b if isinstance(b, int) else b.shape[1] for b in blocks]
    world = torch.empty(2, n, sum(widths), dtype=torch.float64, device=device)
    at = 0
    for blk, k in zip(blocks, widths):
        view = world[:, :, at:at + k]
        view.zero_() if isinstance(blk, int) else view.copy_(blk.permute(2, 0, 1))
        at += k
    return world


def _world_planes(past_w: Tensor, pmask: Tensor, past_all: bool, fut_w: Tensor | None,
                  fmask: Tensor, fut_all: bool, wp_w: Tensor, dest_w: Tensor, P: int,
                  F: int) -> Tensor:
    """[2, N, P + F + W + 1] float64 x / y planes of the past (a masked point: the current
    position, its junk ignored), the future (zero where masked or absent), the waypoints and
    the destination: one buffer, every frame transform in one pass over it."""
    world = _planar([past_w, F if fut_w is None else fut_w, wp_w, dest_w.unsqueeze(1)],
                    past_w.shape[0], past_w.device)
    past_p, fut_p = world[:, :, :P], world[:, :, P:P + F]
    if fut_w is not None and not fut_all:
        fut_p.masked_fill_(~fmask, 0.0)  # zero where masked
    if not past_all:  # masked junk ignored: the current position instead
        past_p.copy_(torch.where(pmask, past_p, past_p[:, :, -1:]))
    return world


def _noisy(origin: Tensor, std: float, generator) -> Tensor:
    """[N, 2] float64 frame origins plus ``std`` x float32 Gaussian noise drawn from
    ``generator``, or from each group's own generator for a list of ``(generator, lo, hi)``
    (rows ``lo:hi``); ``origin`` itself for ``std`` 0 (nothing drawn)."""
    if std <= 0:
        return origin
    n = origin.shape[0]
    groups = generator if isinstance(generator, list) else [(generator, 0, n)]
    noise = torch.cat([torch.randn(hi - lo, 2, generator=g, device=origin.device,
                                   dtype=torch.float32) for g, lo, hi in groups])
    return origin + std * noise.to(torch.float64)


def _frame_features(*, layout: FeatureLayout, world: Tensor, n_past: int, n_future: int,
                    past_mask, fut_mask, wp_width, origin, heading, edge_index
                    ) -> dict[str, Tensor]:
    """Every frame-dependent feature from world-frame points (shared by build and reframe).

    ``world`` [2, N, P + F + W + 1] float64: the x and y planes of the (masked) past, future,
    waypoints and destination (:func:`_planar`); overwritten here. ``past_mask`` [N, P] /
    ``fut_mask`` [N, F] bool, or None where all True (no pass over the points then).
    ``wp_width`` [N, W],
    ``origin`` / ``heading`` [N, 2] float64. Returns float32 ``past`` [N, P, 2], ``future``
    [N, F, 2], ``ctx`` [N, C] with its waypoint and destination blocks filled (the caller
    fills the type and light blocks) and ``edge_attr`` [E, D_e].

    The arithmetic is :func:`~lasil_pyg.scene.frames.world_to_frame`'s, float for float, on
    contiguous planes: an [N, K, 2] tensor against [N, 1, 2] runs 2-element inner loops, and
    a strided [..., 2] write converting to float32 is several times slower than one plane's.
    """
    P, F = n_past, n_future
    n = world.shape[1]
    masks = ((slice(0, P), past_mask), (slice(P, P + F), fut_mask))  # None: all True
    if _plain(world, origin, heading):  # in place
        world.sub_(origin.T.unsqueeze(-1))  # (dx, dy)
        sw = world * heading[:, 1:2]  # (s dx, s dy)
        loc = world.mul_(heading[:, 0:1])  # (c dx, c dy)
        loc[0].add_(sw[1])  # c dx + s dy
        loc[1].sub_(sw[0])  # c dy - s dx
        for sl, mask in masks:
            if mask is not None:  # x * True is x
                loc[:, :, sl].mul_(mask)
    else:  # autograd through the inputs: the same floats, out of place
        d = world - origin.T.unsqueeze(-1)
        cw, sw = d * heading[:, 0:1], d * heading[:, 1:2]
        keep = torch.ones(world.shape[1:], dtype=torch.bool, device=world.device)
        for sl, mask in masks:
            if mask is not None:
                keep[:, sl] = mask
        loc = torch.stack([cw[0] + sw[1], cw[1] - sw[0]]) * keep
    f32, dev = torch.float32, world.device
    past = torch.empty(n, P, 2, dtype=f32, device=dev)
    fut = torch.empty(n, F, 2, dtype=f32, device=dev)
    ctx = torch.empty(n, layout.ctx_dim, dtype=f32, device=dev)
    blocks = layout.unpack_ctx(ctx)  # views into ctx
    wp, dest = blocks["waypoints"], blocks["destination"]
    for j in range(2):  # one plane at a time (converting to float32 as it is written)
        past[..., j].copy_(loc[j, :, :P])
        fut[..., j].copy_(loc[j, :, P:P + F])
        wp[..., j].copy_(loc[j, :, P + F:-1])
        dest[:, j].copy_(loc[j, :, -1])
    wp[..., 2].copy_(wp_width)
    return dict(past=past, ctx=ctx, future=fut,
                edge_attr=_graph.edge_features(origin, heading, edge_index, layout.edge_heading,
                                               dtype=f32))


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
    # world points keep their dtype until they are packed into float64 planes (the same
    # values: where/copy select and convert exactly)
    past_w = as_tensor(past_world).to(device)
    n = past_w.shape[0]
    P, F, W = cfg.n_past, cfg.n_future, cfg.n_waypoints
    _check("past_world", past_w, (None, P, 2))
    pmask = _as(past_mask, torch.bool, device)
    _check("past_mask", pmask, (n, P))
    vt = _as(vtype, torch.long, device).reshape(-1)
    _check("vtype", vt, (n,))
    if n:
        lo, hi = torch.aminmax(vt)
        if lo < 0 or hi >= len(VEHICLE_TYPES):
            raise ValueError(f"build_scene: vtype outside 0..{len(VEHICLE_TYPES) - 1}")
    dest_w = _as(dest_world, f64, device)
    _check("dest_world", dest_w, (n, 2))
    wp_w = as_tensor(waypoints_world).to(device)
    _check("waypoints_world", wp_w, (n, W, 2))
    wp_width = _as(waypoint_width, f64, device)
    _check("waypoint_width", wp_width, (n, W))
    light = _as(light_state, f64, device)
    _check("light_state", light, (n, 4))
    if future_world is None:
        fut_w = None
        fmask = torch.zeros(n, F, dtype=torch.bool, device=device)
    else:
        fut_w = as_tensor(future_world).to(device)
        _check("future_world", fut_w, (n, F, 2))
        fmask = (torch.ones(n, F, dtype=torch.bool, device=device) if future_mask is None
                 else _as(future_mask, torch.bool, device))
        _check("future_mask", fmask, (n, F))
    agent_t = (torch.arange(n, device=device) if agent is None
               else _as(agent, torch.long, device).reshape(-1))
    _check("agent", agent_t, (n,))
    past_all = bool(pmask.all()) if n else True  # the usual case: no masked past
    if not past_all and not bool(pmask[:, -1].all()):
        bad = torch.nonzero(~pmask[:, -1]).flatten()[:5].tolist()
        raise ValueError(f"build_scene: past_mask[:, -1] is False for agents {bad} (rows); "
                         "the current position must be observed")
    inputs = (past_w, pmask, fut_w, fmask, wp_w, wp_width, dest_w, light, vt)
    if n and frame_kernel_applies(cfg.layout, *inputs):
        fut_all = fut_w is not None and bool(fmask.all())
        data = _build_compiled(*inputs, past_all, fut_all, cfg, agent_t, generator, batch)
        if data is not None:
            return data  # else a non-finite input: the torch ops below name it
    fut_all = fut_w is not None and bool(fmask.all())
    world = _world_planes(past_w, pmask, past_all, fut_w, fmask, fut_all, wp_w, dest_w, P, F)
    # a float64 sum is finite iff every entry is (barring overflow of absurd values, which
    # the exact test then clears): one reduction per buffer and one test for all of them
    if not bool(torch.isfinite(world.sum() + wp_width.sum() + light.sum())):
        planes = {"past_world": world[:, :, :P], "dest_world": world[:, :, -1],
                  "waypoints_world": world[:, :, P + F:-1], "waypoint_width": wp_width,
                  "light_state": light, "future_world": world[:, :, P:P + F]}
        for name, t in planes.items():
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"build_scene: {name} contains NaN or inf")

    origin = world[:, :, P - 1].T.contiguous()  # [N, 2] the current positions
    if n:
        origin = _noisy(origin, cfg.origin_noise_std, generator)
    heading = _headings(origin, dest_w, world[:, :, :P].permute(1, 2, 0), pmask)
    edge_index = _graph.neighbour_graph(origin, cfg.radius, cfg.max_neighbors, cfg.self_loop,
                                        batch=batch)
    feats = _frame_features(layout=cfg.layout, world=world, n_past=P, n_future=F,
                            past_mask=None if past_all else pmask,
                            fut_mask=None if fut_all else fmask, wp_width=wp_width, origin=origin,
                            heading=heading, edge_index=edge_index)
    blocks = cfg.layout.unpack_ctx(feats["ctx"])
    blocks["type"].zero_().scatter_(1, vt.unsqueeze(1), 1.0)  # one-hot (vt checked above)
    light_block(light, out=blocks["light"])
    return Data(past=feats["past"], past_mask=pmask, ctx=feats["ctx"], future=feats["future"],
                future_mask=fmask, origin=origin.float(), heading=heading.float(), agent=agent_t,
                vtype=vt, edge_index=edge_index, edge_attr=feats["edge_attr"], num_nodes=n)


def frame_kernel_applies(layout: FeatureLayout, past_w: Tensor, pmask: Tensor,
                         fut_w: Tensor | None, fmask: Tensor, wp_w: Tensor, wp_width: Tensor,
                         dest_w: Tensor, light: Tensor, vt: Tensor) -> bool:
    """Whether :func:`build_scene` computes these inputs' frame features and context in the
    compiled kernel (``lasil_pyg/scene/_frame_kernel.c``, bit-identical to its torch ops):
    the kernel is built, :data:`PURE_SCENE_ENV` is not set (to anything but ``""`` or
    ``"0"``), every input is a CPU tensor, the points (past, future, waypoints) are float32
    or float64 of one dtype, no input needs gradients, and the layout's context is the
    standard one (type one-hot of every vehicle type, waypoints, light block, destination)."""
    if scene_kernel() is None:
        return False
    points = [past_w, wp_w] + ([] if fut_w is None else [fut_w])
    tensors = points + [pmask, fmask, wp_width, dest_w, light, vt]
    if any(t.device.type != "cpu" for t in tensors):
        return False
    if past_w.dtype not in (torch.float32, torch.float64) or any(
            t.dtype != past_w.dtype for t in points):
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    widths = layout.ctx_widths
    return (list(widths) == ["type", "waypoints", "light", "destination"]
            and widths["type"] == len(VEHICLE_TYPES) and widths["light"] == LIGHT_BLOCK
            and widths["destination"] == 2 and widths["waypoints"] == 3 * layout.n_waypoints)


def _numpy(t: Tensor | None) -> np.ndarray | None:
    return None if t is None else t.contiguous().numpy()


def _build_compiled(past_w: Tensor, pmask: Tensor, fut_w: Tensor | None, fmask: Tensor,
                    wp_w: Tensor, wp_width: Tensor, dest_w: Tensor, light: Tensor, vt: Tensor,
                    past_all: bool, fut_all: bool, cfg: SceneConfig, agent_t: Tensor,
                    generator, batch: Tensor | None) -> Data | None:
    """:func:`build_scene` from its checked inputs with the compiled frame features (same
    values bit for bit: tested against the torch ops), or None when an input is not finite
    (nothing drawn from ``generator`` then; the torch ops raise the error naming it)."""
    kernel = scene_kernel()  # not None: frame_kernel_applies
    f64 = torch.float64
    n = past_w.shape[0]
    P, F = cfg.n_past, cfg.n_future
    arrays = [_numpy(past_w), None if past_all else _numpy(pmask), _numpy(fut_w),
              None if fut_w is None or fut_all else _numpy(fmask), _numpy(wp_w),
              _numpy(wp_width), _numpy(dest_w), _numpy(light)]
    if not kernel.finite(*arrays):
        return None
    origin = _noisy(past_w[:, -1].to(f64), cfg.origin_noise_std, generator)

    def past_planes() -> Tensor:  # the torch path's past, for degenerate headings (rare)
        world = _world_planes(past_w, pmask, past_all, fut_w, fmask, fut_all, wp_w, dest_w, P,
                              F)
        return world[:, :, :P].permute(1, 2, 0)

    heading = _headings(origin, dest_w, past_planes, pmask)
    edge_index = _graph.neighbour_graph(origin, cfg.radius, cfg.max_neighbors, cfg.self_loop,
                                        batch=batch)
    f32 = torch.float32
    past = torch.empty(n, P, 2, dtype=f32)
    fut = torch.empty(n, F, 2, dtype=f32)
    ctx = torch.empty(n, cfg.layout.ctx_dim, dtype=f32)
    fut_mode = 0 if fut_w is None else (1 if fut_all else 2)
    kernel.frames(*arrays, _numpy(vt), origin.contiguous().numpy(),
                  heading.contiguous().numpy(), past.numpy(), fut.numpy(), ctx.numpy(),
                  len(VEHICLE_TYPES), not past_all, fut_mode)
    edge_attr = _graph.edge_features(origin, heading, edge_index, cfg.layout.edge_heading,
                                     dtype=f32)
    return Data(past=past, past_mask=pmask, ctx=ctx, future=fut, future_mask=fmask,
                origin=origin.float(), heading=heading.float(), agent=agent_t, vtype=vt,
                edge_index=edge_index, edge_attr=edge_attr, num_nodes=n)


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
    world = _planar([past_w, fut_w, wp_w, dest_w.unsqueeze(1)], n, origin.device)
    feats = _frame_features(layout=lay, world=world, n_past=past_w.shape[1],
                            n_future=fut_w.shape[1], past_mask=pmask, fut_mask=fmask,
                            wp_width=wpf[..., 2], origin=origin, heading=heading,
                            edge_index=batch.edge_index)
    # the one-hot type and light columns: copied bit-exact
    new_blocks = lay.unpack_ctx(feats["ctx"])
    new_blocks["type"].copy_(blocks["type"])
    new_blocks["light"].copy_(blocks["light"])
    out.past, out.ctx, out.future = feats["past"], feats["ctx"], feats["future"]
    out.edge_attr = feats["edge_attr"]
    out.origin, out.heading = origin.float(), heading.float()
    return out
