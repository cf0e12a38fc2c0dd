"""The scene's neighbour graph and its edge features.

Edges
    directed, source ``j`` -> target ``i``, from each of the ``max_neighbors`` nearest other
    agents whose origin lies within ``radius`` of ``i``'s origin, plus a self loop. Ordered by
    target, then self loop first, then neighbours by increasing distance (equal distances:
    by source index). ``edge_attr`` = the source's origin in the target's frame, plus
    ``(cos, sin)`` of the source's heading in the target's frame with ``edge_heading``.

The search, O(N log N), never a dense N x N: ``torch_cluster.knn`` when importable (ties
within its answer by index), else the compiled grid search of ``lasil_pyg.scene.
_frame_kernel`` on the CPU (cells no smaller than the radius; ~30x faster than the tree at
1,000 agents), else a KD-tree (``scipy.spatial.cKDTree``); the last two give the same edges,
ties included (tested against a brute force over all pairs). ``LASIL_PYG_PURE_SCENE=1``
forces the KD-tree, as it forces the scene's other torch paths.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import numpy as np
import torch
from torch import Tensor

from lasil_pyg.scene.frames import _plain, _rot, world_to_frame
from lasil_pyg.scene.kernel import scene_kernel

try:  # optional GPU neighbour search
    import torch_cluster  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - depends on the environment
    torch_cluster = None


# ------------------------------------------------------------------ neighbour search
def _shifted(pos: np.ndarray, batch: np.ndarray | None, radius: float) -> np.ndarray:
    """[N, 2] float64 positions with the scenes of ``batch`` shifted far apart along x (one
    search for all of them; the compiled search shifts them the same way)."""
    pos = pos.astype(np.float64, copy=False)
    if batch is not None and len(pos):
        span = float(pos[:, 0].max() - pos[:, 0].min()) + 4.0 * radius + 10.0
        pos = pos.copy()
        pos[:, 0] += batch.astype(np.float64) * span
    return pos


def _nearest_others(pos: np.ndarray, i: int, radius: float, m: int) -> np.ndarray:
    """The rule for one target ``i`` from all N distances: the ``m`` others of least
    (distance, index) within ``radius``."""
    dx, dy = pos[i, 0] - pos[:, 0], pos[i, 1] - pos[:, 1]
    d = np.sqrt(dx * dx + dy * dy)
    ok = np.flatnonzero((d <= radius) & (np.arange(len(pos)) != i))
    return ok[np.lexsort((ok, d[ok]))][:m]


def _kdtree_edges(pos: np.ndarray, batch: np.ndarray | None, radius: float, m: int,
                  self_loop: bool) -> np.ndarray:
    """[2, E] int64 edges of the rule (module docstring) from a KD-tree query of the
    ``m + 2`` nearest: the query's ties come in the tree's order, so they are sorted by
    index; a target whose ``m``-th and ``m + 1``-th others are at the same distance (the
    tree may have returned any of the tied points) is searched exactly, from all N."""
    from scipy.spatial import cKDTree

    pos = _shifted(pos, batch, radius)
    n = len(pos)
    k = min(m + 2, n)
    rows = np.arange(n, dtype=np.int64)[:, None]
    if k > 0 and m > 0:
        dist, idx = cKDTree(pos).query(pos, k=k,
                                       distance_upper_bound=radius * (1 + 1e-9) + 1e-9)
        dist, idx = dist.reshape(n, k), idx.reshape(n, k).astype(np.int64, copy=False)
        other = (idx < n) & (idx != rows) & (dist <= radius)
        d, j = np.where(other, dist, np.inf), np.where(other, idx, n)
        order = np.lexsort((j, d), axis=1)
        d, j = np.take_along_axis(d, order, 1)[:, :m + 1], np.take_along_axis(j, order, 1)
        j = j[:, :m]
        if d.shape[1] > m:
            for i in np.flatnonzero(np.isfinite(d[:, m]) & (d[:, m] == d[:, m - 1])):
                near = _nearest_others(pos, int(i), radius, m)
                j[i] = n
                j[i, :len(near)] = near
    else:
        j = np.zeros((n, 0), np.int64)
    if self_loop:
        j = np.concatenate([rows, j], axis=1)
    keep = j < n
    return np.stack([j[keep], np.broadcast_to(rows, j.shape)[keep]])


def _cluster_candidates(pos: Tensor, batch: Tensor | None, k: int):
    """torch_cluster.knn -> padded (idx [N, k] with -1, dist [N, k]) sorted by distance."""
    n = pos.shape[0]
    k = min(k, n)
    if n == 0 or k == 0:
        return (torch.zeros((n, 0), dtype=torch.long, device=pos.device),
                torch.zeros((n, 0), dtype=pos.dtype, device=pos.device))
    row, col = torch_cluster.knn(pos, pos, k, batch, batch)  # row: query (target), col: source
    dist = (pos[row] - pos[col]).norm(dim=-1)
    order = torch.argsort(col, stable=True)  # equal distances by source index
    order = order[torch.argsort(dist[order], stable=True)]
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


_SEARCH_CLOCK = threading.local()  # .seconds: [wall, cpu] of the innermost clock, if any


@contextlib.contextmanager
def neighbour_search_clock() -> Iterator[list[float]]:
    """Yields ``[wall, cpu]``: the seconds this thread spends in :func:`neighbour_graph`
    inside the block (the simulator's ``neighbours`` stage). Per thread, so simulators in
    other threads neither add to it nor see it; an enclosing clock gets the same seconds."""
    outer = getattr(_SEARCH_CLOCK, "seconds", None)
    seconds = [0.0, 0.0]
    _SEARCH_CLOCK.seconds = seconds
    try:
        yield seconds
    finally:
        _SEARCH_CLOCK.seconds = outer
        if outer is not None:
            outer[0] += seconds[0]
            outer[1] += seconds[1]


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
        sorted by target, then self loop, then increasing distance (ties: by source).
    """
    seconds = getattr(_SEARCH_CLOCK, "seconds", None)
    if seconds is None:
        return _search(origin, radius, max_neighbors, self_loop, batch)
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        return _search(origin, radius, max_neighbors, self_loop, batch)
    finally:
        seconds[0] += time.perf_counter() - t0
        seconds[1] += time.thread_time() - c0


def _search(origin: Tensor, radius: float, max_neighbors: int, self_loop: bool,
            batch: Tensor | None) -> Tensor:
    """:func:`neighbour_graph`'s search (see there)."""
    origin = torch.as_tensor(origin)
    device = origin.device
    n = origin.shape[0]
    k = int(max_neighbors) + 1  # + the agent itself
    kernel = scene_kernel()
    if torch_cluster is None and kernel is not None:
        edges = _grid_edges(kernel, origin, batch, float(radius), int(max_neighbors),
                            self_loop)
        if edges is not None:
            return edges.to(device)
    if torch_cluster is None:
        b = None if batch is None else batch.detach().cpu().numpy()
        return torch.from_numpy(_kdtree_edges(origin.detach().cpu().numpy(), b, float(radius),
                                              int(max_neighbors), self_loop)).to(device)
    idx_t, dist_t = _cluster_candidates(origin.detach().float(), batch, k)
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


def _grid_edges(kernel, origin: Tensor, batch: Tensor | None, radius: float,
                max_neighbors: int, self_loop: bool) -> Tensor | None:
    """[2, E] int64 CPU edges of the compiled grid search (the rule's edges, see the
    kernel's header), or None when it declines (a position not finite, a negative radius):
    the KD-tree then runs."""
    if max_neighbors < 0:
        return None
    pos = origin.detach().cpu().to(torch.float64).contiguous()
    b = None if batch is None else batch.detach().cpu().to(torch.int64).contiguous().numpy()
    n = pos.shape[0]
    cap = n * (max_neighbors + 1)
    buf = torch.empty(2, cap, dtype=torch.int64)
    e = kernel.neighbours(pos.numpy(), b, radius, max_neighbors, self_loop, buf[0].numpy(),
                          buf[1].numpy())
    return None if e is None else buf[:, :e].clone()


def edge_features(origin: Tensor, heading: Tensor, edge_index: Tensor, with_heading: bool,
                  dtype: torch.dtype | None = None) -> Tensor:
    """[E, D_e] ``edge_attr``: the source origin in the target frame (+ relative heading).

    ``origin`` / ``heading`` [N, 2], ``edge_index`` [2, E]; ``dtype``: of the result
    (default ``origin``'s; the float arithmetic is done in ``origin``'s dtype and rounded
    once as it is written). ``D_e`` = 2, or 4 ``with_heading``.

    One gather per end from a packed [N, 4] table (x, y, cos, sin), then the products of
    :func:`~lasil_pyg.scene.frames.world_to_frame` on its columns.
    """
    src, dst = edge_index
    if not _plain(origin, heading):  # autograd: the plain expression
        rel = world_to_frame(origin[src], origin[dst], heading[dst])
        if with_heading:
            cd, sd = _rot(heading[dst])
            cs, ss = _rot(heading[src])
            rel = torch.cat([rel, torch.stack([cd * cs + sd * ss, cd * ss - sd * cs], -1)], -1)
        return rel if dtype is None else rel.to(dtype)
    kernel = scene_kernel()
    if (kernel is not None and origin.device.type == "cpu" and heading.device.type == "cpu"
            and origin.dtype == heading.dtype == torch.float64 and dtype == torch.float32
            and src.dtype == dst.dtype == torch.int64):
        out = torch.empty(src.shape[0], 4 if with_heading else 2, dtype=dtype)
        kernel.edge_attr(origin.contiguous().numpy(), heading.contiguous().numpy(),
                         src.contiguous().numpy(), dst.contiguous().numpy(), out.numpy())
        return out
    table = torch.cat([origin, heading], dim=1)  # [N, 4]
    a, b = table.index_select(0, src).T, table.index_select(0, dst).T  # [4, E] source, target
    out = torch.empty(src.shape[0], 4 if with_heading else 2,
                      dtype=torch.result_type(origin, heading) if dtype is None else dtype,
                      device=origin.device)
    dx, dy = a[0] - b[0], a[1] - b[1]
    cd, sd = b[2], b[3]
    torch.add(cd * dx, sd * dy, out=out[:, 0])  # c dx + s dy
    torch.sub(cd * dy, sd * dx, out=out[:, 1])  # c dy - s dx
    if with_heading:
        cs, ss = a[2], a[3]
        torch.add(cd * cs, sd * ss, out=out[:, 2])
        torch.sub(cd * ss, sd * cs, out=out[:, 3])
    return out
