"""Post-processing of planned trajectories: on-road projection and LQR smoothing.

One implementation, used by the closed-loop simulator (training rollouts, evaluation,
``simulate``) and by the trajectory-figure callback, so what a figure shows is what the
simulator executes.

Projection modes (:data:`PROJECTIONS`):

``'route'`` (default)
    every planned position is moved into the vehicle's own **route corridor**: the
    centre line of its remaining route (the lanes of the route edges and the junction
    connections between them) buffered by half the road width at each point. A point
    inside the corridor is unchanged; a point outside moves to the nearest corridor point
    (its nearest centre-line point plus the lateral offset clamped to half the width). A
    sample that falls on a crossing or opposite road at a junction therefore stays on the
    vehicle's road instead of being captured by the other one.
``'road'``
    the nearest point of *any* lane or junction of the network
    (:meth:`~lasil_pyg.roads.surface.RoadSurface.project_to_road`).

Pure, vectorised tensor functions (no per-vehicle loop). On the CPU, without gradients,
:func:`project_to_corridor` runs in the optional compiled kernel
``lasil_pyg.sim._corridor_kernel`` where it is built (``setup.py``; see
:func:`corridor_kernel`): the same values bit for bit, several times faster.
"""

from __future__ import annotations

import math
import os
import threading

import torch
from torch import Tensor

from lasil_pyg.scene.kernel import norm2_rounding, scene_kernel
from lasil_pyg.sim_config import PROJECTIONS  # noqa: F401  (re-exported)

try:  # the optional compiled projection (setup.py builds it where it can)
    from lasil_pyg.sim import _corridor_kernel as _KERNEL
except ImportError:  # not built (no C compiler at install time): the torch ops
    _KERNEL = None

_INSET_M = 1e-3  # stay this far inside the corridor boundary (float32 rounding)

PURE_PROJECTION_ENV = "LASIL_PYG_PURE_PROJECTION"
"""Set to ``1`` to make :func:`project_to_corridor` use its torch ops, not the compiled kernel."""


def project_to_corridor(points: Tensor, centre: Tensor, width: Tensor) -> Tensor:
    """Move points into per-agent polyline corridors.

    Args:
        points: [N, K, 2] points of each agent (m).
        centre: [N, C, 2] corridor centre line of each agent, ordered along the route
            (``C >= 1``; repeated end points are allowed and form zero-length segments).
        width: [N, C] road width (m) at each centre-line point (the corridor is
            ``width / 2`` to either side, linearly interpolated along each segment).

    Returns:
        [N, K, 2] projected points: unchanged where within the corridor, else the nearest
        point of the corridor boundary moved ``1 mm`` inside.

    Where :func:`corridor_kernel` applies (CPU float32/float64 inputs of one dtype, ``C >=
    2``, no gradient needed), the compiled kernel computes it, bit-identical to the torch
    ops below (which otherwise run: on a GPU, with gradients, or
    :data:`PURE_PROJECTION_ENV` set).
    """
    if points.shape[0] == 0:
        return points
    fused = corridor_kernel(points, centre, width)
    if fused is not None:
        pts = points.detach().contiguous()
        out = torch.empty_like(pts)
        _KERNEL.project(pts.numpy(), centre.detach().contiguous().numpy(),
                        width.detach().contiguous().numpy(), out.numpy(), _INSET_M, fused)
        return out
    return _project_torch(points, centre, width)


def _project_torch(points: Tensor, centre: Tensor, width: Tensor) -> Tensor:
    """:func:`project_to_corridor` in torch ops (``N >= 1``): any device, differentiable."""
    n, c, k = centre.shape[0], centre.shape[1], points.shape[1]
    if c == 1:  # a single point: a disc of half the width
        q = centre.expand(n, k, 2)
        half = (width[:, :1] / 2).expand(n, k)
    else:
        # x and y as contiguous [N, C] planes (strided operands slow every op below)
        cx, cy = centre[..., 0].contiguous(), centre[..., 1].contiguous()
        ax, ay = cx[:, :-1], cy[:, :-1]  # segments a -> a + ab, [N, S]
        abx, aby = cx[:, 1:] - ax, cy[:, 1:] - ay
        len2 = (abx * abx + aby * aby).clamp_min(1e-12)
        best = _nearest_segment(points, ax, ay, abx, aby, len2)  # [N, K]
        # the chosen segment's foot, in the operations the search used (so bit-equal to it)
        # and outside no_grad (differentiable in the points and the corridor, as before)
        bax, bay, babx, baby = (v.gather(1, best) for v in (ax, ay, abx, aby))
        px, py = points[..., 0], points[..., 1]
        tb = (((px - bax) * babx + (py - bay) * baby) / len2.gather(1, best)).clamp(0.0, 1.0)
        q = torch.stack([bax + tb * babx, bay + tb * baby], dim=-1)
        w0, w1 = width[:, :-1].gather(1, best), width[:, 1:].gather(1, best)
        half = (w0 + tb * (w1 - w0)) / 2
    off = points - q
    dist = off.norm(dim=-1)
    limit = (half - _INSET_M).clamp_min(0.0)
    scale = torch.where(dist > half, limit / dist.clamp_min(1e-12), torch.ones_like(dist))
    return q + off * scale.unsqueeze(-1)


_NORM_FUSED: dict[torch.dtype, bool | None] = {}  # per dtype: which norm torch computes


def corridor_kernel(points: Tensor, centre: Tensor, width: Tensor) -> bool | None:
    """Whether :func:`project_to_corridor` runs these inputs in the compiled kernel: None
    (the torch ops) or its ``fused_norm`` flag.

    None where the kernel is not built, :data:`PURE_PROJECTION_ENV` is set (to anything
    but ``""`` or ``"0"``), an input is not a CPU float32/float64 tensor of the shapes
    (and one dtype) documented there, ``C < 2``, or gradients are needed (grad mode on and
    an input requiring grad: the torch ops are differentiable).

    The flag: ATen rounds the norm of a 2-vector ``(x, y)`` as ``sqrt(fma(y, y, x * x))``
    where its vectorised CPU kernels (AVX2/AVX512) run, as ``sqrt(x * x + y * y)`` where
    the scalar ones run. The first call per dtype runs both kernel variants and the torch
    ops on a fixed probe problem and keeps the one bit-equal to the torch ops (None, i.e.
    the torch ops from then on, if neither is).
    """
    if _KERNEL is None or os.environ.get(PURE_PROJECTION_ENV, "") not in ("", "0"):
        return None
    dtype = points.dtype
    if dtype not in (torch.float32, torch.float64) or centre.dtype != dtype \
            or width.dtype != dtype:
        return None
    if points.device.type != "cpu" or centre.device.type != "cpu" \
            or width.device.type != "cpu":
        return None
    if points.dim() != 3 or centre.dim() != 3 or width.dim() != 2:
        return None
    n, c = centre.shape[0], centre.shape[1]
    if c < 2 or points.shape[0] != n or points.shape[2] != 2 or centre.shape[2] != 2 \
            or tuple(width.shape) != (n, c):
        return None
    if torch.is_grad_enabled() and (points.requires_grad or centre.requires_grad
                                    or width.requires_grad):
        return None
    if dtype not in _NORM_FUSED:
        _NORM_FUSED[dtype] = _probe_norm(dtype)
    return _NORM_FUSED[dtype]


def _probe_norm(dtype: torch.dtype) -> bool | None:
    """The kernel's ``fused_norm`` flag that reproduces the torch ops in this process (see
    :func:`corridor_kernel`), or None unless exactly one does. The probe: points up to ~40 m
    off 64 wiggly corridors near the origin (so the outputs keep the last bits of the
    distances, which tell the two norms apart)."""
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode(False), torch.no_grad():
        centre = torch.cumsum(torch.randn(64, 24, 2, generator=g, dtype=dtype), 1)
        width = torch.rand(64, 24, generator=g, dtype=dtype) * 4.0
        points = centre[:, 1:-1] + torch.randn(64, 22, 2, generator=g, dtype=dtype) * 12.0
        want = _project_torch(points, centre, width)
        agree = []
        for fused in (True, False):
            out = torch.empty_like(points)
            _KERNEL.project(points.numpy(), centre.numpy(), width.numpy(), out.numpy(),
                            _INSET_M, fused)
            if torch.equal(out, want):
                agree.append(fused)
    return agree[0] if len(agree) == 1 else None


_CHUNK_ELEMENTS = 1 << 20  # (point, segment) pairs per pass of the nearest-segment search
_WORKSPACE = threading.local()


def _workspace(numel: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """Two flat scratch buffers of ``numel`` elements (``like``'s dtype and device).

    On the CPU they are kept between calls (per thread and dtype, at most
    ``2 * _CHUNK_ELEMENTS`` elements): the fresh pages of a new multi-megabyte tensor cost
    about as much as the arithmetic done in them. Elsewhere the allocator caches anyway.
    """
    if like.device.type != "cpu":
        return (torch.empty(numel, dtype=like.dtype, device=like.device),
                torch.empty(numel, dtype=like.dtype, device=like.device))
    bufs = _WORKSPACE.__dict__.setdefault("bufs", {})
    buf = bufs.get(like.dtype)
    if buf is None or buf.shape[1] < numel:
        with torch.inference_mode(False):  # a normal tensor, writable in and out of it
            buf = bufs[like.dtype] = torch.empty(2, max(numel, 1 << 16), dtype=like.dtype)
    return buf[0, :numel], buf[1, :numel]


@torch.no_grad()
def _nearest_segment(points: Tensor, ax: Tensor, ay: Tensor, abx: Tensor, aby: Tensor,
                     len2: Tensor) -> Tensor:
    """[N, K] index of the nearest segment of every point (the first of least distance).

    ``points`` [N, K, 2]; segments ``a -> a + ab`` by their components [N, S] (rows with a
    contiguous last dimension) and squared lengths ``len2`` [N, S] (clamped > 0). The foot
    ``a + t ab`` (``t`` clamped to [0, 1]) of every (point, segment) pair is computed in
    the float operations of the direct ``[N, K, S, 2]`` form, so the distances and the
    choice are bit-identical to it; but x and y run as separate ``[N, K, S]`` planes
    updated in place in two reused buffers, chunked over the agents (instead of ~10 fresh
    tensors of up to twice the size and 4 gathers over them): about 5x faster on a CPU.
    """
    n, k, s = points.shape[0], points.shape[1], ax.shape[1]
    px, py = points[..., 0:1].contiguous(), points[..., 1:2].contiguous()  # [N, K, 1]
    step = max(1, _CHUNK_ELEMENTS // max(k * s, 1))
    buf_t, buf_y = _workspace(min(n, step) * k * s, points)
    out = []
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        shape = (hi - lo, k, s)
        qx, qy = px[lo:hi], py[lo:hi]
        sx, sy, sbx, sby, sl2 = (v[lo:hi, None] for v in (ax, ay, abx, aby, len2))
        t = torch.sub(qx, sx, out=buf_t[:math.prod(shape)].view(shape))
        tmp = torch.sub(qy, sy, out=buf_y[:math.prod(shape)].view(shape))
        t.mul_(sbx)
        tmp.mul_(sby)
        t.add_(tmp).div_(sl2).clamp_(0.0, 1.0)  # (p - a) . ab / |ab|^2 in [0, 1]
        fy = torch.mul(t, sby, out=tmp).add_(sy)
        fx = t.mul_(sbx).add_(sx)
        dx = torch.sub(qx, fx, out=fx).square_()  # (p - foot)^2 per axis
        dy = torch.sub(qy, fy, out=fy).square_()
        # min(dim).indices: argmin's first index of the least value (NaN counting as least
        # in both), several times faster on a CPU
        out.append(dx.add_(dy).min(dim=-1).indices)
    return out[0] if len(out) == 1 else torch.cat(out)


def initial_velocity(current: Tensor, previous: Tensor, has_previous: Tensor,
                     first_plan: Tensor, speed: Tensor | None, dt: float) -> Tensor:
    """[N, 2] velocity the LQR starts from.

    The backward difference ``(current - previous) / dt`` where a previous position exists;
    otherwise (a vehicle that just entered) its speed (``speed`` [N] m/s, 0 when None)
    pointing at its first planned position ``first_plan`` [N, 2].
    """
    first = first_plan - current
    unit = first / first.norm(dim=1, keepdim=True).clamp_min(1e-6)
    spd = torch.zeros_like(current[:, 0]) if speed is None else speed
    fallback = unit * spd[:, None]
    return torch.where(has_previous.reshape(-1, 1), (current - previous) / dt, fallback)


def _lqr_columns_kernel(plan: Tensor, current: Tensor, previous: Tensor,
                        has_previous: Tensor, speed: Tensor | None) -> bool | None:
    """The ``fused_norm`` flag of the compiled LQR input (``lasil_pyg/scene/
    _frame_kernel.c`` ``lqr_columns``: :func:`initial_velocity` and the smoother's stacked
    columns), or None where the torch ops run: the kernel not built or switched off
    (``LASIL_PYG_PURE_SCENE``), gradients needed (an input requiring them under grad mode:
    the torch ops are differentiable), an input not a float32 (``has_previous``
    bool) CPU tensor of ``[N, 2]`` / ``[N, F, 2]`` / ``[N]``, or the norm's rounding unknown
    (:func:`~lasil_pyg.scene.kernel.norm2_rounding`)."""
    if scene_kernel() is None:
        return None
    ts = [plan, current, previous, *([] if speed is None else [speed])]
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return None
    if not (all(t.dtype == torch.float32 and t.device.type == "cpu" for t in ts)
            and has_previous.dtype == torch.bool and has_previous.device.type == "cpu"
            and plan.dim() == 3 and current.dim() == previous.dim() == 2
            and has_previous.dim() == 1 and (speed is None or speed.dim() == 1)):
        return None
    return norm2_rounding()


class PlanPostprocessor:
    """The simulator's post-processing of plans (projection, then LQR smoothing), as one object
    the simulator and the trajectory-figure callback share.

    Args:
        cfg: the switches (``project``, ``projection``, ``lqr``, ``lqr_eta``,
            ``lqr_discretisation``) of a :class:`~lasil_pyg.sim_config.SimConfig`.
        dt: the step length (s) of the plans (the period's / cache's ``dt``).
        surface: drivable surface for ``projection='road'`` (None: no road projection).

    The LQR map is built once per plan length (the policy's future ``F``).
    """

    def __init__(self, cfg, dt: float, surface=None):
        self.cfg = cfg
        self.dt = float(dt)
        self.surface = surface
        self._lqr: dict[int, object] = {}

    def lqr(self, n_steps: int):
        """The :class:`~lasil_pyg.sim.lqr.LQRSmoother` of ``n_steps``-step plans."""
        from lasil_pyg.sim.lqr import LQRSmoother

        n = int(n_steps)
        if n not in self._lqr:
            self._lqr[n] = LQRSmoother(n, self.dt, self.cfg.lqr_eta, self.cfg.lqr_discretisation)
        return self._lqr[n]

    def project(self, plan: Tensor, corridor=None) -> Tensor:
        """``plan`` [N, F, 2] projected as ``cfg`` says: into the route corridor (``corridor``
        = (centre [N, C, 2], width [N, C]), or a callable returning it) or onto the surface.
        Unchanged when ``cfg.project`` is off or the mode's input is missing."""
        if not self.cfg.project:
            return plan
        if self.cfg.projection == "route":
            if corridor is None:
                return plan
            centre, width = corridor() if callable(corridor) else corridor
            return project_to_corridor(plan, centre.to(plan.dtype), width.to(plan.dtype))
        if self.surface is None:
            return plan
        flat = plan.reshape(-1, 2).detach().cpu().numpy()
        proj = torch.as_tensor(self.surface.project_to_road(flat), dtype=plan.dtype)
        return proj.to(plan.device).view_as(plan)

    def smooth(self, plan: Tensor, current: Tensor, previous: Tensor, has_previous: Tensor,
               speed: Tensor | None) -> Tensor:
        """LQR smoothing of ``plan`` [N, F, 2] from the current position [N, 2] and the
        :func:`initial_velocity`; unchanged when ``cfg.lqr`` is off."""
        if not self.cfg.lqr:
            return plan
        lqr = self.lqr(plan.shape[1])
        fused = _lqr_columns_kernel(plan, current, previous, has_previous, speed)
        if fused is not None:  # v0 and the stacked columns in one compiled pass (bit-equal)
            n, k = plan.shape[0], plan.shape[1]
            cols = torch.empty(k + 2, 2 * n, dtype=plan.dtype)
            scene_kernel().lqr_columns(current.contiguous().numpy(),
                                       previous.contiguous().numpy(),
                                       has_previous.contiguous().numpy(),
                                       plan.contiguous().numpy(),
                                       None if speed is None else speed.contiguous().numpy(),
                                       self.dt, fused, cols.numpy())
            return lqr.from_columns(cols)
        v0 = initial_velocity(current, previous, has_previous, plan[:, 0], speed, self.dt)
        return lqr(current, v0, plan)

    def __call__(self, plan: Tensor, current: Tensor, previous: Tensor, has_previous: Tensor,
                 speed: Tensor | None = None, corridor=None) -> Tensor:
        """:meth:`project`, then :meth:`smooth`."""
        plan = self.project(plan, corridor)
        return self.smooth(plan, current, previous, has_previous, speed)
