"""The scene's neighbour graph and its edge features.

Edges
    directed, source ``j`` -> target ``i``, from each of the ``max_neighbors`` nearest other
    agents whose origin lies within ``radius`` of ``i``'s origin, plus a self loop. Ordered by
    target, then self loop first, then neighbours by increasing distance. ``edge_attr`` = the
    source's origin in the target's frame, plus ``(cos, sin)`` of the source's heading in the
    target's frame with ``edge_heading``. The search is a KD-tree (``scipy.spatial.cKDTree``)
    or ``torch_cluster.knn`` when importable: O(N log N), no dense N x N.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lasil_pyg.scene.frames import _plain, _rot, world_to_frame

try:  # optional GPU neighbour search
    import torch_cluster  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - depends on the environment
    torch_cluster = None


# ------------------------------------------------------------------ neighbour search
def _kdtree_candidates(pos: np.ndarray, batch: np.ndarray | None, k: int, radius: float):
    """KD-tree k-nearest within radius -> (idx [N, k] with -1 = none, dist [N, k]).

    ``pos`` [N, 2], ``batch`` [N] scene of each point or None.
    """
    from scipy.spatial import cKDTree

    pos = pos.astype(np.float64, copy=False)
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
    dist, idx = dist.reshape(n, k), idx.reshape(n, k).astype(np.int64, copy=False)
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
    if torch_cluster is None:
        # the KD-tree's answer is on the CPU: select the edges there too (NumPy's per-call
        # cost on these [N, k] arrays is a fraction of torch's), in the same order
        b = None if batch is None else batch.detach().cpu().numpy()
        i_np, d_np = _kdtree_candidates(origin.detach().cpu().numpy(), b, k, float(radius))
        return torch.from_numpy(_select_edges(i_np, d_np, float(radius), int(max_neighbors),
                                              self_loop)).to(device)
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


def _select_edges(idx: np.ndarray, dist: np.ndarray, radius: float, max_neighbors: int,
                  self_loop: bool) -> np.ndarray:
    """[2, E] int64 edges from candidates ``idx`` / ``dist`` [N, k] (-1 = none): per target
    (row, in order) its self loop, then the first ``max_neighbors`` other candidates within
    ``radius`` (the rule of the torch path of :func:`neighbour_graph`)."""
    n, k = idx.shape
    rows = np.arange(n, dtype=np.int64)[:, None]
    keep = dist <= radius
    keep &= idx >= 0
    keep &= idx != rows
    if k == max_neighbors + 1:  # the usual k: the cap only drops a fully kept row's last one
        keep[:, -1] &= ~keep.all(axis=1)
    elif k > max_neighbors:
        keep &= np.cumsum(keep, axis=1) <= max_neighbors
    if self_loop:
        keep = np.concatenate([np.ones((n, 1), bool), keep], axis=1)
        idx = np.concatenate([rows, idx], axis=1)
        k += 1
    return np.stack([idx[keep], np.broadcast_to(rows, (n, k))[keep]])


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
