"""The gathers over a prepared period, once, in torch: history window, waypoints ahead of the
route progress, light state of an edge at a time, route-progress update.

Expert scenes (:func:`lasil_pyg.scene.scene_from_period`), the closed-loop simulator
(:mod:`lasil_pyg.sim.simulator`), ``prepare`` (the cache's ``prog``) and
:meth:`~lasil_pyg.roads.schedule.LightSchedule.state` all call these functions, so what a
policy is trained on and what it sees in simulation are the same computation, not two
implementations kept equal by tests.

Pure tensor code on any device, no per-vehicle Python loop, importing nothing of the package
but :mod:`lasil_pyg.constants` and :mod:`lasil_pyg.scene.kernel` (the optional compiled
kernel, which :meth:`RouteArrays.advance` and the route gathers use on the CPU:
bit-identical, ``LASIL_PYG_PURE_SCENE=1`` forces the torch ops): a period is read through
its attributes (a :class:`~lasil_pyg.data.cache.PeriodData` or anything with the same
fields).

Route arrays (:class:`RouteArrays`) are ragged: row ``r``'s polyline is
``xy[start[r] : start[r] + length[r]]``, points ``route_ds`` metres apart; a route index
(``prog``) is an index into the row's own polyline, clamped to its ends.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from lasil_pyg.constants import LIGHT_CODES, LIGHT_GREEN, LIGHT_NONE, LIGHT_RED

# re-exported: callers and tests import the switch from here too
from lasil_pyg.scene.kernel import (  # noqa: F401
    PURE_SCENE_ENV,
    norm2_rounding,
    scene_kernel,
    scene_kernel_off,
)

__all__ = ["LightArrays", "PeriodTensors", "RouteArrays", "as_tensor", "light_block",
           "light_state", "period_tensors", "waypoint_stride"]


def as_tensor(a, dtype: torch.dtype | None = None, device: torch.device | str | None = None
              ) -> Tensor:
    """A tensor sharing ``a``'s memory where it can (a read-only memory map included: the
    gathers never write to their inputs), converted to ``dtype`` / ``device`` otherwise."""
    if isinstance(a, Tensor):
        return a.to(device=device, dtype=dtype) if (dtype or device) else a
    arr = np.asarray(a)
    if not arr.flags.c_contiguous or arr.dtype.byteorder not in "=|":
        arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("="))
    with warnings.catch_warnings():  # read-only arrays: shared, never written
        warnings.simplefilter("ignore", UserWarning)
        t = torch.from_numpy(arr)
    return t.to(device=device, dtype=dtype) if (dtype or device) else t


def waypoint_stride(spacing_m: float, route_ds: float) -> int:
    """Route points between two waypoints ``spacing_m`` apart (at least 1)."""
    return max(1, int(round(float(spacing_m) / float(route_ds))))


# --------------------------------------------------------------------------- lights
@dataclass
class LightArrays:
    """A light schedule as one tensor (see :class:`~lasil_pyg.roads.schedule.LightSchedule`):
    ``table`` [E, 3] float64 columns cycle (0 = no light), green start, green duration."""

    table: Tensor

    @classmethod
    def of(cls, schedule, device: torch.device | str | None = None) -> LightArrays:
        return cls(torch.stack([as_tensor(getattr(schedule, n), torch.float64, device)
                                for n in ("cycle", "green_start", "green_duration")], dim=1))

    def state(self, edge: Tensor, t: float | Tensor) -> Tensor:
        """[N] edges at period time ``t`` -> [N, 4] float32 (:func:`light_state`)."""
        return light_state(self.table, edge, t)


def light_state(table: Tensor, edge: Tensor, t: float | Tensor) -> Tensor:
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
    clamped = edge.clamp(0, n_edges - 1)
    known = clamped == edge  # in [0, E)
    rows = table.index_select(0, clamped)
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


def light_block(state: Tensor, out: Tensor | None = None) -> Tensor:
    """[N, 4] :func:`light_state` -> [N, 6] context block (one-hot none/red/green + 3 times).

    ``out``: an [N, 6] tensor (e.g. a view of a scene's context) to write the block into,
    rounded to its dtype; returned.
    """
    code = state[:, 0].round().long().clamp(0, LIGHT_CODES - 1)
    if out is None:
        onehot = torch.nn.functional.one_hot(code, LIGHT_CODES).to(state.dtype)
        return torch.cat([onehot, state[:, 1:4]], dim=1)
    out[:, :LIGHT_CODES].zero_().scatter_(1, code.unsqueeze(1), 1.0)  # code is in range
    out[:, LIGHT_CODES:].copy_(state[:, 1:4])
    return out


# --------------------------------------------------------------------------- routes
@dataclass
class RouteArrays:
    """Ragged route polylines: row ``r`` is ``xy[start[r] : start[r] + length[r]]``."""

    xy: Tensor  # [M, 2] float32
    width: Tensor  # [M] float32
    edge: Tensor  # [M] integer edge index of each point
    start: Tensor  # [R] long
    length: Tensor  # [R] long (>= 1)

    def select(self, rows: Tensor) -> RouteArrays:
        """A compact copy holding only ``rows`` (in that order): the simulator's window."""
        rows = rows.long()
        length = self.length[rows]
        start = torch.cumsum(length, 0) - length
        n = int(length.sum())
        ridx = (torch.repeat_interleave(self.start[rows] - start, length)
                + torch.arange(n, device=length.device))
        return RouteArrays(self.xy.index_select(0, ridx).contiguous(),
                           self.width.index_select(0, ridx).contiguous(),
                           self.edge.index_select(0, ridx).long(), start, length)

    def to(self, device: torch.device | str) -> RouteArrays:
        return RouteArrays(*(t.to(device) for t in (self.xy, self.width, self.edge, self.start,
                                                      self.length)))

    @staticmethod
    def cat(parts: list[RouteArrays]) -> RouteArrays:
        """The rows of ``parts`` one after the other (row ``r`` of part ``i`` becomes row
        ``sum(len(parts[j].length) for j < i) + r``)."""
        if len(parts) == 1:
            return parts[0]
        offsets = torch.cumsum(torch.tensor([0] + [len(q.xy) for q in parts[:-1]]), 0)
        return RouteArrays(torch.cat([q.xy for q in parts]), torch.cat([q.width for q in parts]),
                           torch.cat([q.edge.long() for q in parts]),
                           torch.cat([q.start + int(o) for q, o in zip(parts, offsets)]),
                           torch.cat([q.length for q in parts]))

    # The gathers below index flat points between each row's bounds (first, last point):
    # ``clamp(start + prog + k, start, last)`` is ``start + min(max(prog + k, 0), length - 1)``
    # in integers, with fewer [N, K] passes; large xy gathers move one 64-bit word per point
    # (the two float32 coordinates' bits, copied unchanged), about twice as fast as [M, 2]
    # rows.
    def _bounds(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """(first [N], last [N]) flat point index of ``rows``."""
        first = self.start.index_select(0, rows)
        return first, (first + self.length.index_select(0, rows)).sub_(1)

    def _xy_at(self, flat: Tensor) -> Tensor:
        """``xy`` at flat indices ``flat`` (any shape) -> ``[*flat.shape, 2]``."""
        xy = self.xy
        if flat.dim() == 1 and flat.numel() < 4096:
            return xy.index_select(0, flat)
        if (flat.numel() >= 4096 and xy.dtype == torch.float32 and xy.is_contiguous()
                and xy.storage_offset() % 2 == 0):
            words = xy.view(torch.int64).view(-1)  # [M]: one word per point
            return words.index_select(0, flat.reshape(-1)).view(torch.float32).view(
                *flat.shape, 2)
        return xy.index_select(0, flat.reshape(-1)).view(*flat.shape, 2)

    @staticmethod
    def _flat(first: Tensor, last: Tensor, prog: Tensor, k: Tensor) -> Tensor:
        """[N, K] flat indices of route indices ``prog + k`` clamped to ``first..last``."""
        flat = (first + prog).unsqueeze(1) + k
        return torch.minimum(torch.maximum(flat, first.unsqueeze(1), out=flat),
                             last.unsqueeze(1), out=flat)

    def index(self, rows: Tensor, prog: Tensor, k: Tensor) -> Tensor:
        """[N, K] flat point indices of route indices ``prog[:, None] + k[None, :]`` of
        ``rows`` [N], clamped to each route's ends."""
        return self._flat(*self._bounds(rows), prog, k)

    def _rows(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """(start [N], length [N]) of ``rows``."""
        return self.start.index_select(0, rows), self.length.index_select(0, rows)

    def points(self, rows: Tensor, prog: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
        """Centre-line points ``[N, K, 2]`` and widths ``[N, K]`` at ``prog + k`` (clamped).

        ``index_select`` on flat indices: much cheaper than 2-D advanced indexing on CPU;
        on the CPU the compiled kernel gathers them (the same bits).
        """
        kernel = self._gather_kernel(rows, prog, k)
        if kernel is not None:
            return self._gather(kernel, rows, prog, k, with_edge=False)[:2]
        flat = self.index(rows, prog, k)
        return self._xy_at(flat), self.width.index_select(0, flat.view(-1)).view(flat.shape)

    def here(self, rows: Tensor, prog: Tensor) -> Tensor:
        """[N] flat index of the route point at ``prog`` (clamped to the route's end)."""
        start, length = self._rows(rows)
        return start + torch.minimum(prog, length - 1)

    def point_at(self, rows: Tensor, prog: Tensor) -> Tensor:
        """[N, 2] the route point at ``prog``."""
        return self._xy_at(self.here(rows, prog))

    def edge_at(self, rows: Tensor, prog: Tensor) -> Tensor:
        """[N] edge of the route point at ``prog`` (clamped)."""
        return self.edge.index_select(0, self.here(rows, prog)).long()

    def waypoints(self, rows: Tensor, prog: Tensor, n: int, stride: int
                  ) -> tuple[Tensor, Tensor, Tensor]:
        """The ``n`` waypoints ahead of route index ``prog`` [N] of ``rows`` [N].

        Waypoint ``k`` is ``(k + 1) * stride`` route points ahead, clamped to the route's end.
        Returns ``xy [N, n, 2]``, ``width [N, n]`` and ``edge [N]`` (the edge at ``prog``).
        """
        k = torch.arange(int(stride), (n + 1) * int(stride), int(stride), device=prog.device)
        kernel = self._gather_kernel(rows, prog, k)
        if kernel is not None:
            return self._gather(kernel, rows, prog, k, with_edge=True)
        first, last = self._bounds(rows)
        flat = self._flat(first, last, prog, k)
        here = torch.minimum(first + prog, last)
        return (self._xy_at(flat), self.width.index_select(0, flat.view(-1)).view(flat.shape),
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

        On the CPU without gradients (float32 points and positions, int64 indices) the
        compiled kernel computes it, bit-identical (``tests/test_frame_kernel.py``).
        """
        kernel = self._advance_kernel(rows, prog, pos, moved)
        if kernel is not None:
            out = torch.empty(prog.shape[0], dtype=torch.long)
            kernel.advance(self.xy.numpy(), self.start.numpy(), self.length.numpy(),
                           rows.contiguous().numpy(), prog.contiguous().numpy(),
                           pos.contiguous().numpy(), moved.contiguous().numpy(),
                           float(route_ds), int(window), out.numpy())
            return out
        first, last = self._bounds(rows)
        k = torch.arange(0, int(window) + 1, device=prog.device)
        # flat candidates start + min(prog + k, length - 1) (prog + k is never clamped below)
        cand = torch.minimum((first + prog).unsqueeze(1) + k, last.unsqueeze(1))
        pts = self._xy_at(cand)
        # squared distance per axis, in place (the floats of (pts - pos)^2 summed over x, y)
        dx = (pts[..., 0] - pos[:, 0:1]).square_()
        d = dx.add_((pts[..., 1] - pos[:, 1:2]).square_())
        reach = torch.ceil(moved / float(route_ds)) + 3.0
        d.masked_fill_(~(k.to(d.dtype) <= reach[:, None]), math.inf)
        # min(dim).indices = argmin's first least index (NaN as least), much cheaper on CPU
        return cand.gather(1, d.min(dim=1, keepdim=True).indices).squeeze(1).sub_(first)

    def _gather_kernel(self, rows: Tensor, prog: Tensor, k: Tensor):
        """The compiled kernel where :meth:`points` / :meth:`waypoints` gather in it (built,
        not switched off, CPU tensors, float32 points and widths, int64 indices and edges),
        else None."""
        kernel = scene_kernel()
        if kernel is None:
            return None
        ts = (self.xy, self.width, self.edge, self.start, self.length, rows, prog, k)
        ok = (all(t.device.type == "cpu" for t in ts)
              and self.xy.dtype == self.width.dtype == torch.float32
              and all(t.dtype == torch.long for t in ts[2:])
              and all(t.is_contiguous() for t in ts[:5]))
        return kernel if ok else None

    def _gather(self, kernel, rows: Tensor, prog: Tensor, k: Tensor, with_edge: bool
                ) -> tuple[Tensor, Tensor, Tensor | None]:
        """The compiled gather of :meth:`points` (+ the edge at ``prog``, :meth:`waypoints`)."""
        n, K = rows.shape[0], k.shape[0]
        xy = torch.empty(n, K, 2)
        width = torch.empty(n, K)
        edge = torch.empty(n, dtype=torch.long) if with_edge else None
        kernel.route_points(self.xy.numpy(), self.width.numpy(), self.edge.numpy(),
                            self.start.numpy(), self.length.numpy(), rows.contiguous().numpy(),
                            prog.contiguous().numpy(), k.contiguous().numpy(), xy.numpy(),
                            width.numpy(), None if edge is None else edge.numpy())
        return xy, width, edge

    def _advance_kernel(self, rows: Tensor, prog: Tensor, pos: Tensor, moved: Tensor):
        """The compiled kernel where :meth:`advance` runs in it (see there), else None."""
        kernel = scene_kernel()
        if kernel is None:
            return None
        ts = (self.xy, self.start, self.length, rows, prog, pos, moved)
        if any(t.device.type != "cpu" for t in ts) or not (
                self.xy.dtype == pos.dtype == moved.dtype == torch.float32
                and self.start.dtype == self.length.dtype == rows.dtype == prog.dtype
                == torch.long and self.xy.is_contiguous() and self.start.is_contiguous()
                and self.length.is_contiguous()):
            return None
        if torch.is_grad_enabled() and (pos.requires_grad or moved.requires_grad):
            return None
        return kernel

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
        first, last = self._bounds(rows)
        at_end = prog >= last - first  # prog >= length - 1
        # elementwise: the geometry only for the (usually few or no) rows at their end
        if not bool(at_end.any()):
            return at_end
        sub = torch.nonzero(at_end).squeeze(1)
        first, last, pos = (t.index_select(0, sub) for t in (first, last, pos))
        # the last point and the one before it (the last again on a one-point route)
        ends = self._xy_at(torch.cat([last, torch.maximum(last - 1, first)]))
        end, prev = ends[:len(last)], ends[len(last):]
        beyond = ((pos - end) * (end - prev)).sum(-1) > 0
        return at_end.index_copy_(0, sub, beyond | (last <= first))  # length < 2


# -------------------------------------------------------------------------- periods
@dataclass
class PeriodTensors:
    """A prepared period's arrays as tensors (memory shared with the period's arrays on the
    CPU), with the gathers scenes and the simulator read from it."""

    pos: Tensor  # [P, 2] float32
    speed: Tensor  # [P] float32
    edge: Tensor  # [P] integer
    prog: Tensor  # [P] integer
    first_step: Tensor  # [V] long
    n_steps: Tensor  # [V] long
    offset: Tensor  # [V] long
    vtype: Tensor  # [V] long
    routes: RouteArrays  # one row per vehicle
    lights: LightArrays
    dt: float
    route_ds: float
    table: Tensor | None = None
    """[V, 4] long per vehicle: point index minus first step, first step, last step, index of
    the last point (one gather gives them all)."""

    def __post_init__(self) -> None:
        if self.table is None:
            last = self.first_step + self.n_steps - 1
            self.table = torch.stack([self.offset - self.first_step, self.first_step, last,
                                      self.offset + self.n_steps - 1], dim=1)

    @classmethod
    def of(cls, period, device: torch.device | str = "cpu") -> PeriodTensors:
        dev = torch.device(device)
        t = lambda name, dtype=None: as_tensor(getattr(period, name), dtype, dev)  # noqa: E731
        ro = as_tensor(period.route_offset, torch.long, dev)
        return cls(pos=t("pos", torch.float32), speed=t("speed", torch.float32),
                   edge=t("edge"), prog=t("prog"), first_step=t("first_step", torch.long),
                   n_steps=t("n_steps", torch.long), offset=t("offset", torch.long),
                   vtype=t("vtype", torch.long),
                   routes=RouteArrays(t("route_xy", torch.float32),
                                      t("route_width", torch.float32), t("route_edge"),
                                      ro[:-1], ro[1:] - ro[:-1]),
                   lights=LightArrays.of(period.lights, dev), dt=float(period.dt),
                   route_ds=float(period.route_ds))

    @property
    def n_vehicles(self) -> int:
        return int(self.first_step.shape[0])

    def destination(self, veh: Tensor) -> Tensor:
        """[N, 2] final recorded position of vehicles ``veh``."""
        return self.pos.index_select(0, self.table[:, 3].index_select(0, veh))

    def current_point(self, veh: Tensor, step: int) -> Tensor:
        """[N] point index of vehicles ``veh`` at ``step`` (they must be observed there)."""
        return self.table[:, 0].index_select(0, veh) + int(step)

    def point_index(self, veh: Tensor, steps: Tensor) -> tuple[Tensor, Tensor]:
        """Point indices of vehicles ``veh`` [N] at ``steps`` ([N, K], [K] or [N, 1]).

        Returns ``(index [N, K] long, valid [N, K] bool)``; invalid entries index the
        vehicle's nearest observed point so gathers stay in range.
        """
        tab = self.table.index_select(0, veh)
        base, first, last = tab[:, 0:1], tab[:, 1:2], tab[:, 2:3]
        valid = (steps >= first) & (steps <= last)
        return base + torch.clamp(steps, first, last), valid

    def window(self, veh: Tensor, step: int | Tensor, n_past: int, n_future: int
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Recorded past and future around ``step`` (scalar or [N]) of vehicles ``veh`` [N].

        Returns ``past [N, n_past, 2]`` (oldest first, last = ``step``), ``past_mask``,
        ``future [N, n_future, 2]`` (steps ``step+1 .. step+n_future``), ``future_mask``;
        float32 positions, zero where the mask is False.
        """
        if isinstance(step, Tensor):
            rel = torch.arange(-n_past + 1, n_future + 1, device=veh.device)
            steps = step.reshape(-1, 1) + rel[None, :]
        else:
            steps = torch.arange(int(step) - n_past + 1, int(step) + n_future + 1,
                                 device=veh.device)
        idx, valid = self.point_index(veh, steps)
        xy = self.pos.index_select(0, idx.flatten()).view(*idx.shape, 2)
        xy = torch.where(valid.unsqueeze(-1), xy, torch.zeros((), dtype=xy.dtype))
        return xy[:, :n_past], valid[:, :n_past], xy[:, n_past:], valid[:, n_past:]


def period_tensors(period, device: torch.device | str = "cpu") -> PeriodTensors:
    """:class:`PeriodTensors` of ``period`` on ``device``, made once per period and device
    (kept on the period object; a pickled period leaves them behind)."""
    dev = torch.device(device)
    cache = period.__dict__.setdefault("_tensors", {})
    key = tuple(id(getattr(period, n)) for n in _PERIOD_ARRAYS)  # an array replaced: rebuild
    hit = cache.get(dev)
    if hit is None or hit[0] != key:
        hit = cache[dev] = (key, PeriodTensors.of(period, dev))
    return hit[1]


_PERIOD_ARRAYS = ("pos", "speed", "edge", "prog", "first_step", "n_steps", "offset", "vtype",
                  "route_offset", "route_xy", "route_width", "route_edge", "lights")
