"""HMM / Viterbi map matching of resampled tracks onto the edges of a SUMO network.

The matcher follows the hidden-Markov formulation of Newson & Krumm (2009) with three
changes that make it fast and fix the failure modes reported for LeuvenMapMatching on pNEUMA:

* **Sparse observations.** A track sampled every 0.4 s is thinned to one HMM observation per
  ``obs_spacing`` metres travelled (plus its first and last point); stationary vehicles add no
  observations. Every one of the ``T`` original steps is afterwards assigned to the matched
  route by a windowed projection (monotone along the route), so per-step edges, lanes and
  distances come for free.
* **Vectorised everything.** Candidates of all observations of many tracks come from one grid
  query over lane segments; emissions (distance to the lane centre line and heading
  agreement) and transitions (route distance vs straight-line distance) are computed as
  ``[O, K]`` and ``[O-1, K, K]`` arrays; the Viterbi recursion runs over all tracks of a
  batch at once (one numpy step per observation index, not per track).
* **Shortest paths from a cached, bounded Dijkstra** on the edge graph (an arc ``a -> b`` for
  every connection, weight ``(len(a) + len(b)) / 2`` so that path weight minus the two half
  end-edges is exactly the length of the intermediate edges). Rows are computed lazily per
  source edge with :func:`scipy.sparse.csgraph.dijkstra` and kept in a dense ``[E, E]`` cache.

Route rules (documented, the fixes asked for by the paper):

* routes are sequences of edges joined by network connections, never jumps;
* moving backwards on the same edge by at most ``back_tolerance`` metres is noise (route
  distance 0), further backwards is impossible (no loop around the block to come back);
* a cycle in the assembled route whose interior holds no observation is cut out (no circular
  detours through routing nodes far from the trajectory);
* observations without any candidate within ``search_radius`` (a track leaving the network
  at the recording border) are left out of the HMM; their steps keep the nearest route point
  and report its (large) distance, so callers can trim them;
* when no transition connects two consecutive observations (within ``route_bound``), the HMM
  restarts; pieces are joined by an unbounded shortest path when one exists, otherwise the
  longest piece is kept and the other steps get edge ``-1`` (``reason`` says so).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

_NEG = -np.inf


@dataclass
class MatchResult:
    """Result of matching one track of ``T`` steps.

    Attributes:
        route: ordered, connected list of edge indices (into ``network.edge_ids``).
        edge_per_step: [T] int32 matched edge, -1 where the step is not on the route.
        lane_per_step: [T] int32 matched lane (index into ``network.lane_ids``), -1 unknown.
        dist_per_step: [T] float32 distance (m) from the step to its matched lane centre line.
        ok: True when a route was found.
        reason: empty, or why the match failed / is partial.
        occ_per_step: [T] int32 index into ``route`` of each step's edge (-1 unknown).
        arc_per_step: [T] float32 position along the route (sum of edge lengths, m).
    """

    route: list[int]
    edge_per_step: np.ndarray
    lane_per_step: np.ndarray
    dist_per_step: np.ndarray
    ok: bool
    reason: str = ""
    occ_per_step: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    arc_per_step: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    @classmethod
    def failed(cls, n_steps: int, reason: str) -> MatchResult:
        minus = np.full(n_steps, -1, dtype=np.int32)
        return cls([], minus, minus.copy(), np.full(n_steps, np.inf, np.float32), False, reason,
                   minus.copy(), np.zeros(n_steps, np.float32))


def _successor_pairs(network) -> tuple[np.ndarray, np.ndarray]:
    """(from, to) edge pairs of every connection between two non-internal edges."""
    if hasattr(network, "succ_ptr") and hasattr(network, "succ_idx"):
        ptr = np.asarray(network.succ_ptr, dtype=np.int64)
        dst = np.asarray(network.succ_idx, dtype=np.int64)
        src = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
    else:
        src = np.asarray(network.conn_from_edge, dtype=np.int64)
        dst = np.asarray(network.conn_to_edge, dtype=np.int64)
    keep = (src >= 0) & (dst >= 0)
    pairs = np.unique(np.stack([src[keep], dst[keep]], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


class MapMatcher:
    """HMM map matcher on the lanes of a road network.

    Args:
        network: a :class:`~lasil_pyg.roads.network.RoadNetwork` (uses ``edge_ids``,
            ``edge_length``, ``lane_shape``, ``lane_edge`` and ``succ_ptr``/``succ_idx`` or
            ``conn_from_edge``/``conn_to_edge``).
        sigma: emission scale (m) of the distance to a lane centre line.
        beta: transition scale (m) of ``|route distance - straight-line distance|``.
        heading_weight: emission penalty ``heading_weight * (1 - cos(angle))`` between the
            track's direction of travel and the lane direction (opposite lanes of a two-way
            street are only a few metres apart, the heading tells them apart).
        max_candidates: candidate edges kept per observation.
        search_radius: candidates are lanes within this distance (m).
        obs_spacing: one HMM observation per this many metres travelled.
        back_tolerance: backward motion on one edge up to this (m) is noise.
        route_bound: shortest paths longer than this (m) are not considered by transitions.
        end_min_logp: leading/trailing observations whose best emission log-probability is
            below this are treated as off the network (tracks crossing the border).
        end_trim: a first/last route edge the track covers by less than this (m) is dropped
            (the track starts/ends inside a junction).
        edge_mask: optional [E] bool, edges allowed in routes (e.g. no footways).
    """

    def __init__(
        self,
        network,
        sigma: float = 4.0,
        beta: float = 10.0,
        heading_weight: float = 4.0,
        max_candidates: int = 8,
        search_radius: float = 30.0,
        obs_spacing: float = 15.0,
        back_tolerance: float = 15.0,
        route_bound: float = 3000.0,
        end_min_logp: float = -4.5,
        end_trim: float = 1.0,
        edge_mask: np.ndarray | None = None,
    ):
        self.network = network
        self.sigma = float(sigma)
        self.beta = float(beta)
        self.heading_weight = float(heading_weight)
        self.K = int(max_candidates)
        self.R = float(search_radius)
        self.obs_spacing = float(obs_spacing)
        self.back_tolerance = float(back_tolerance)
        self.route_bound = float(route_bound)
        self.end_min_logp = float(end_min_logp)
        self.end_trim = float(end_trim)
        self.n_edges = len(network.edge_ids)
        self.edge_length = np.asarray(network.edge_length, dtype=np.float64)
        self._build_segments(edge_mask)
        self._build_grid()
        self._build_graph()

    # ------------------------------------------------------------------ set-up
    def _build_segments(self, edge_mask: np.ndarray | None) -> None:
        """Lane centre lines as segments, split to at most ``search_radius`` long."""
        lane_edge = np.asarray(self.network.lane_edge, dtype=np.int64)
        a_list, b_list, lane_list, s_list = [], [], [], []
        for lane, shape in enumerate(self.network.lane_shape):
            e = lane_edge[lane]
            if e < 0 or (edge_mask is not None and not edge_mask[e]):
                continue
            pts = np.asarray(shape, dtype=np.float64)[:, :2]
            if len(pts) < 2:
                continue
            seg = np.diff(pts, axis=0)
            seg_len = np.hypot(seg[:, 0], seg[:, 1])
            n_sub = np.maximum(1, np.ceil(seg_len / self.R).astype(np.int64))
            # sub-segment k of segment i covers fractions [k/n, (k+1)/n]
            idx = np.repeat(np.arange(len(seg)), n_sub)
            k = np.arange(len(idx)) - np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
            f0 = k / n_sub[idx]
            f1 = (k + 1) / n_sub[idx]
            a = pts[idx] + seg[idx] * f0[:, None]
            b = pts[idx] + seg[idx] * f1[:, None]
            lane_len = max(float(seg_len.sum()), 1e-6)
            s0 = (np.concatenate([[0.0], np.cumsum(seg_len)])[idx] + seg_len[idx] * f0)
            # positions along the lane, rescaled to the edge length (lanes of one edge share it)
            scale = self.edge_length[e] / lane_len
            a_list.append(a)
            b_list.append(b)
            lane_list.append(np.full(len(a), lane))
            s_list.append(np.stack([s0 * scale, (s0 + seg_len[idx] / n_sub[idx]) * scale], 1))
        if not a_list:
            raise ValueError("MapMatcher: the network has no lanes to match on")
        self.seg_a = np.concatenate(a_list)
        self.seg_b = np.concatenate(b_list)
        self.seg_lane = np.concatenate(lane_list).astype(np.int32)
        self.seg_edge = lane_edge[self.seg_lane].astype(np.int32)
        self.seg_s = np.concatenate(s_list)
        d = self.seg_b - self.seg_a
        self.seg_len = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        self.seg_dir = d / self.seg_len[:, None]
        # edge -> its segments (CSR), for the per-step projection onto a route
        order = np.argsort(self.seg_edge, kind="stable")
        self._edge_seg_order = order
        self._edge_seg_ptr = np.concatenate(
            [[0], np.cumsum(np.bincount(self.seg_edge, minlength=self.n_edges))])

    def _build_grid(self) -> None:
        """Uniform grid: cell -> segments within ``search_radius`` of any point of the cell."""
        c = self.R
        lo = np.minimum(self.seg_a, self.seg_b).min(axis=0) - 2 * c
        hi = np.maximum(self.seg_a, self.seg_b).max(axis=0) + 2 * c
        self._g0 = lo
        self._gn = np.ceil((hi - lo) / c).astype(np.int64) + 1
        bb_lo = np.floor((np.minimum(self.seg_a, self.seg_b) - c - lo) / c).astype(np.int64)
        bb_hi = np.floor((np.maximum(self.seg_a, self.seg_b) + c - lo) / c).astype(np.int64)
        nx = bb_hi[:, 0] - bb_lo[:, 0] + 1
        ny = bb_hi[:, 1] - bb_lo[:, 1] + 1
        cnt = nx * ny
        seg = np.repeat(np.arange(len(cnt)), cnt)
        k = np.arange(len(seg)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        cx = bb_lo[seg, 0] + k % nx[seg]
        cy = bb_lo[seg, 1] + k // nx[seg]
        cell = cx * self._gn[1] + cy
        order = np.argsort(cell, kind="stable")
        self._cell_seg = seg[order].astype(np.int64)
        self._cell_ptr = np.concatenate(
            [[0], np.cumsum(np.bincount(cell, minlength=int(self._gn[0] * self._gn[1])))])

    def _build_graph(self) -> None:
        src, dst = _successor_pairs(self.network)
        self._succ_pairs = (src, dst)
        w = 0.5 * (self.edge_length[src] + self.edge_length[dst])
        self._graph = csr_matrix((np.maximum(w, 1e-3), (src, dst)),
                                 shape=(self.n_edges, self.n_edges))
        self._between = np.full((self.n_edges, self.n_edges), np.inf, dtype=np.float32)
        self._pred = np.full((self.n_edges, self.n_edges), -1, dtype=np.int32)
        self._have_row = np.zeros(self.n_edges, dtype=bool)

    def _ensure_rows(self, sources: np.ndarray) -> None:
        """Compute (bounded) shortest-path rows of the sources not cached yet."""
        need = np.unique(sources[~self._have_row[sources]])
        if len(need) == 0:
            return
        dist, pred = dijkstra(self._graph, directed=True, indices=need,
                              return_predecessors=True,
                              limit=self.route_bound + self.edge_length.max())
        half = 0.5 * self.edge_length
        between = dist - half[need, None] - half[None, :]
        between = np.maximum(between, 0.0)  # inf stays inf
        between[np.arange(len(need)), need] = np.inf  # a -> a only as "same edge"
        between[between > self.route_bound] = np.inf
        self._between[need] = between.astype(np.float32)
        self._pred[need] = pred.astype(np.int32)
        self._have_row[need] = True

    def shortest_between(self, a: int, b: int, bounded: bool = True) -> list[int] | None:
        """Intermediate edges of the shortest path from the end of ``a`` to the start of ``b``
        (``[]`` for a direct connection), or ``None`` when ``b`` is unreachable."""
        if bounded:
            self._ensure_rows(np.array([a]))
            if not np.isfinite(self._between[a, b]):
                return None
            pred_row = self._pred[a]
        else:
            dist, pred_row = dijkstra(self._graph, directed=True, indices=a,
                                      return_predecessors=True)
            if not np.isfinite(dist[b]) or a == b:
                return None
        path = []
        x = int(pred_row[b])
        while x != a:
            if x < 0:
                return None
            path.append(x)
            x = int(pred_row[x])
        return path[::-1]

    # --------------------------------------------------------------- candidates
    def _candidates(self, obs: np.ndarray, heading: np.ndarray, has_heading: np.ndarray):
        """Top-K candidate edges per observation.

        Returns ``edge [O, K]`` (-1 padding), ``s [O, K]`` (position along the edge, m),
        ``logp [O, K]`` (emission log-probability, -inf padding).
        """
        n_obs = len(obs)
        K = self.K
        c = np.floor((obs - self._g0) / self.R).astype(np.int64)
        inside = ((c >= 0) & (c < self._gn)).all(axis=1)
        cell = np.where(inside, c[:, 0] * self._gn[1] + c[:, 1], 0)
        start = np.where(inside, self._cell_ptr[cell], 0)
        cnt = np.where(inside, self._cell_ptr[cell + 1] - start, 0)
        oi = np.repeat(np.arange(n_obs), cnt)
        seg = self._cell_seg[np.repeat(start, cnt) + np.arange(len(oi))
                             - np.repeat(np.cumsum(cnt) - cnt, cnt)]
        p = obs[oi]
        a = self.seg_a[seg]
        u = self.seg_dir[seg]
        t = np.clip(((p - a) * u).sum(1), 0.0, self.seg_len[seg])
        q = a + u * t[:, None]
        d = np.hypot(p[:, 0] - q[:, 0], p[:, 1] - q[:, 1])
        near = d <= self.R
        oi, seg, t, d = oi[near], seg[near], t[near], d[near]
        logp = -0.5 * (d / self.sigma) ** 2
        cos = (heading[oi] * self.seg_dir[seg]).sum(1)
        logp = logp - np.where(has_heading[oi], self.heading_weight * (1.0 - cos), 0.0)
        edge = self.seg_edge[seg]
        s = self.seg_s[seg, 0] + t / self.seg_len[seg] * (self.seg_s[seg, 1] - self.seg_s[seg, 0])
        # best segment per (obs, edge)
        order = np.lexsort((-logp, edge, oi))
        oi, edge, s, logp = oi[order], edge[order], s[order], logp[order]
        first = np.ones(len(oi), dtype=bool)
        first[1:] = (oi[1:] != oi[:-1]) | (edge[1:] != edge[:-1])
        oi, edge, s, logp = oi[first], edge[first], s[first], logp[first]
        # top-K edges per obs
        order = np.lexsort((-logp, oi))
        oi, edge, s, logp = oi[order], edge[order], s[order], logp[order]
        grp_start = np.searchsorted(oi, oi, side="left")
        rank = np.arange(len(oi)) - grp_start
        keep = rank < K
        out_e = np.full((n_obs, K), -1, dtype=np.int64)
        out_s = np.zeros((n_obs, K))
        out_l = np.full((n_obs, K), _NEG)
        out_e[oi[keep], rank[keep]] = edge[keep]
        out_s[oi[keep], rank[keep]] = s[keep]
        out_l[oi[keep], rank[keep]] = logp[keep]
        return out_e, out_s, out_l

    # -------------------------------------------------------------- transitions
    def _transitions(self, e0, s0, e1, s1, straight):
        """[N, K, K] transition log-probabilities between candidate sets (N pairs)."""
        valid0 = e0 >= 0
        valid1 = e1 >= 0
        a = np.where(valid0, e0, 0)
        b = np.where(valid1, e1, 0)
        self._ensure_rows(np.unique(a[valid0]))
        same = a[:, :, None] == b[:, None, :]
        ds = s1[:, None, :] - s0[:, :, None]
        d_same = np.where(ds >= -self.back_tolerance, np.maximum(ds, 0.0), np.inf)
        between = self._between[a[:, :, None], b[:, None, :]].astype(np.float64)
        d_diff = (self.edge_length[a] - s0)[:, :, None] + between + s1[:, None, :]
        dist = np.where(same, d_same, d_diff)
        logt = -np.abs(dist - straight[:, None, None]) / self.beta
        ok = valid0[:, :, None] & valid1[:, None, :] & np.isfinite(dist)
        return np.where(ok, logt, _NEG)

    # ------------------------------------------------------------------ public
    def match(self, xy: np.ndarray, heading: np.ndarray | None = None) -> MatchResult:
        """Match one track ``xy`` [T, 2] (network m, one row per step); ``heading`` [T]
        (radians, optional) replaces the heading estimated from the motion."""
        return self.match_many([xy], None if heading is None else [heading])[0]

    def _select_obs(self, xy: np.ndarray) -> np.ndarray:
        """Indices of the HMM observations: first, last, one per ``obs_spacing`` m."""
        n = len(xy)
        if n <= 2:
            return np.arange(n)
        step = np.hypot(*np.diff(xy, axis=0).T)
        k = np.floor(np.concatenate([[0.0], np.cumsum(step)]) / self.obs_spacing)
        sel = np.flatnonzero(np.diff(k) > 0) + 1
        return np.unique(np.concatenate([[0], sel, [n - 1]]))

    def match_many(self, tracks: list[np.ndarray],
                   headings: list[np.ndarray] | None = None) -> list[MatchResult]:
        """Match a batch of tracks (each [T_i, 2]); the HMM runs over all at once."""
        n_tr = len(tracks)
        if n_tr == 0:
            return []
        tracks = [np.asarray(x, dtype=np.float64).reshape(-1, 2) for x in tracks]
        sel = [self._select_obs(x) for x in tracks]
        n_obs = np.array([len(s) for s in sel], dtype=np.int64)
        obs = np.concatenate([x[s] for x, s in zip(tracks, sel)]) if n_obs.sum() else \
            np.zeros((0, 2))
        tr_of = np.repeat(np.arange(n_tr), n_obs)
        off = np.concatenate([[0], np.cumsum(n_obs)])
        # heading of travel at each observation: central difference of neighbouring obs
        nxt = np.minimum(np.arange(len(obs)) + 1, off[tr_of + 1] - 1)
        prv = np.maximum(np.arange(len(obs)) - 1, off[tr_of])
        dv = obs[nxt] - obs[prv]
        norm = np.hypot(dv[:, 0], dv[:, 1])
        has_h = norm > 2.0
        hvec = dv / np.maximum(norm, 1e-9)[:, None]
        if headings is not None:
            h = np.concatenate([np.asarray(hh, dtype=np.float64)[s]
                                for hh, s in zip(headings, sel)])
            fin = np.isfinite(h)
            hvec[fin] = np.stack([np.cos(h[fin]), np.sin(h[fin])], 1)
            has_h = has_h | fin
        cand_e, cand_s, cand_l = self._candidates(obs, hvec, has_h)
        # observations with no candidate are left out of the HMM, and so are leading and
        # trailing runs of poorly matching ones (track beyond the network's border)
        has_c = cand_e[:, 0] >= 0
        good = cand_l[:, 0] >= self.end_min_logp
        pos = np.arange(len(obs))
        first_good = np.minimum.reduceat(np.where(good, pos, len(obs)), off[:-1])
        last_good = np.maximum.reduceat(np.where(good, pos, -1), off[:-1])
        none_good = first_good > last_good
        first_good = np.where(none_good, off[:-1], first_good)
        last_good = np.where(none_good, off[1:] - 1, last_good)
        usable = has_c & (pos >= first_good[tr_of]) & (pos <= last_good[tr_of])
        u_idx = np.flatnonzero(usable)
        u_tr = tr_of[u_idx]
        u_cnt = np.bincount(u_tr, minlength=n_tr)
        u_off = np.concatenate([[0], np.cumsum(u_cnt)])
        E, S, L = cand_e[u_idx], cand_s[u_idx], cand_l[u_idx]
        P = obs[u_idx]
        n_u = len(u_idx)
        # transitions between consecutive usable observations of the same track
        if n_u > 1:
            straight = np.hypot(*(P[1:] - P[:-1]).T)
            trans = self._transitions(E[:-1], S[:-1], E[1:], S[1:], straight)
        else:
            trans = np.zeros((0, self.K, self.K))
        # batched Viterbi over tracks, indexed by local observation number
        delta = np.full((n_u, self.K), _NEG)
        back = np.full((n_u, self.K), -1, dtype=np.int64)
        has = u_cnt > 0
        delta[u_off[:-1][has]] = L[u_off[:-1][has]]
        for t in range(1, int(u_cnt.max()) if n_u else 0):
            act = np.flatnonzero(u_cnt > t)
            g = u_off[act] + t
            score = delta[g - 1][:, :, None] + trans[g - 1]
            best = score.argmax(axis=1)
            bval = np.take_along_axis(score, best[:, None, :], axis=1)[:, 0, :]
            new = bval + L[g]
            broken = ~np.isfinite(new).any(axis=1)
            new[broken] = L[g[broken]]  # restart the chain
            best[broken] = -1
            delta[g] = new
            back[g] = best
        # backtrack (batched)
        choice = np.zeros(n_u, dtype=np.int64)
        last = u_off[1:][has] - 1
        choice[last] = delta[last].argmax(axis=1)
        for t in range(int(u_cnt.max()) - 2 if n_u else -1, -1, -1):
            act = np.flatnonzero(u_cnt > t + 1)
            g = u_off[act] + t
            nb = back[g + 1, choice[g + 1]]
            restart = nb < 0
            choice[g] = np.where(restart, delta[g].argmax(axis=1), nb)
        brk = np.zeros(n_u, dtype=bool)
        if n_u:
            brk = back[np.arange(n_u), choice] < 0
        ch_e = E[np.arange(n_u), choice]
        ch_s = S[np.arange(n_u), choice]
        results = []
        for i in range(n_tr):
            lo, hi = u_off[i], u_off[i + 1]
            T = len(tracks[i])
            if hi == lo:
                results.append(MatchResult.failed(T, "off-network: no road within "
                                                     f"{self.R:g} m of any point"))
                continue
            brk_i = brk[lo:hi].copy()
            brk_i[0] = True
            results.append(self._assemble(tracks[i], sel[i][usable[off[i]:off[i + 1]]],
                                          ch_e[lo:hi], ch_s[lo:hi], brk_i))
        return results

    # ----------------------------------------------------------------- routes
    def _assemble(self, xy, obs_steps, ch_e, ch_s, brk) -> MatchResult:
        """Route from the Viterbi states, then every step projected onto it."""
        pieces: list[tuple[list[int], list[int]]] = []  # (route, occurrence per obs)
        route: list[int] = []
        occ: list[int] = []
        for j in range(len(ch_e)):
            e = int(ch_e[j])
            if brk[j]:
                if route:
                    pieces.append((route, occ))
                route, occ = [e], [0]
                continue
            if e == route[-1] and ch_s[j] >= ch_s[j - 1] - self.back_tolerance:
                occ.append(len(route) - 1)
                continue
            mid = self.shortest_between(route[-1], e)
            route.extend(mid if mid is not None else [])
            route.append(e)
            occ.append(len(route) - 1)
        pieces.append((route, occ))
        reason = ""
        # join pieces when the network connects them (unbounded search), else keep the longest
        joined = [pieces[0]]
        for r, o in pieces[1:]:
            pr, po = joined[-1]
            mid = None if r[0] == pr[-1] else self.shortest_between(pr[-1], r[0], bounded=False)
            if r[0] == pr[-1]:
                shift = len(pr) - 1
                joined[-1] = (pr + r[1:], po + [x + shift for x in o])
            elif mid is not None:
                shift = len(pr) + len(mid)
                joined[-1] = (pr + mid + r, po + [x + shift for x in o])
            else:
                joined.append((r, o))
        if len(joined) > 1:
            sizes = [len(o) for _, o in joined]
            keep = int(np.argmax(sizes))
            first_obs = sum(sizes[:keep])
            reason = f"partial: {len(joined)} unconnected pieces, kept the longest"
            route, occ = joined[keep]
            obs_steps = obs_steps[first_obs:first_obs + sizes[keep]]
            ch_s = ch_s[first_obs:first_obs + sizes[keep]]
        else:
            route, occ = joined[0]
        route, occ = _cut_cycles(route, occ)
        obs_steps = np.asarray(obs_steps)
        ch_s = np.asarray(ch_s, dtype=np.float64)
        res = self._project_steps(xy, route, obs_steps, np.asarray(occ), ch_s, reason,
                                  len(joined) > 1)
        if len(route) > 1 and self.end_trim > 0:
            r2, o2, s2 = self._trim_route_ends(route, occ, ch_s, res)
            if len(r2) != len(route):
                res = self._project_steps(xy, r2, obs_steps, np.asarray(o2), s2, reason,
                                          len(joined) > 1)
        return res

    def _trim_route_ends(self, route, occ, ch_s, res: MatchResult):
        """Drop a first (last) route edge on which the steps cover less than ``end_trim``
        metres: the track starts (ends) inside the junction, where the vehicle's centre is
        still on the edge it leaves while it already drives on the next one."""
        occ = np.asarray(occ, dtype=np.int64)
        found = res.occ_per_step >= 0
        if not found.any():
            return route, list(occ), ch_s
        arc = res.arc_per_step[found]
        start = np.concatenate([[0.0], np.cumsum(self.edge_length[np.asarray(route)])])
        if len(route) > 1 and start[1] - arc.min() < self.end_trim:
            on0 = occ == 0
            route = route[1:]
            start = start[1:] - start[1]
            ch_s = np.where(on0, 0.0, ch_s)
            occ = np.maximum(occ - 1, 0)
            arc = arc - (self.edge_length[res.route[0]])
        if len(route) > 1 and arc.max() - start[-2] < self.end_trim:
            last = occ == len(route) - 1
            ch_s = np.where(last, self.edge_length[route[-2]], ch_s)
            route = route[:-1]
            occ = np.minimum(occ, len(route) - 1)
        return route, list(occ), ch_s

    def _project_steps(self, xy, route, obs_steps, occ, ch_s, reason, partial) -> MatchResult:
        T = len(xy)
        route_arr = np.asarray(route, dtype=np.int64)
        start = np.concatenate([[0.0], np.cumsum(self.edge_length[route_arr])])
        anchor = np.maximum.accumulate(start[occ] + ch_s)
        # every step's window of admissible route positions, from the surrounding anchors
        k = np.searchsorted(obs_steps, np.arange(T), side="right")  # anchors at or before
        # before the first / after the last anchor the route position cannot differ from it
        # by much more than the straight-line distance to that anchor's point
        d_first = np.hypot(*(xy - xy[obs_steps[0]]).T)
        d_last = np.hypot(*(xy - xy[obs_steps[-1]]).T)
        prev_a = np.where(k > 0, anchor[np.maximum(k - 1, 0)], anchor[0] - 1.5 * d_first)
        next_a = np.where(k < len(anchor), anchor[np.minimum(k, len(anchor) - 1)],
                          anchor[-1] + 1.5 * d_last)
        on_anchor = (k > 0) & (obs_steps[np.maximum(k - 1, 0)] == np.arange(T))
        next_a = np.where(on_anchor, prev_a, next_a)
        margin = max(10.0, 3.0 * self.sigma)  # anchors are off by about sigma
        lo = prev_a - margin
        hi = next_a + margin
        if partial:  # steps outside the kept piece are not on the route
            lo = np.where(np.arange(T) < obs_steps[0], np.inf, lo)
            hi = np.where(np.arange(T) > obs_steps[-1], -np.inf, hi)
        # lane segments of all route occurrences, with their route-arc range
        ptr = self._edge_seg_ptr
        cnt = ptr[route_arr + 1] - ptr[route_arr]
        occ_of = np.repeat(np.arange(len(route_arr)), cnt)
        seg = self._edge_seg_order[np.repeat(ptr[route_arr], cnt) + np.arange(cnt.sum())
                                   - np.repeat(np.cumsum(cnt) - cnt, cnt)]
        arc0 = start[occ_of] + self.seg_s[seg, 0]
        arc1 = start[occ_of] + self.seg_s[seg, 1]
        best_seg = np.full(T, -1, dtype=np.int64)
        best_d = np.full(T, np.inf)
        best_t = np.zeros(T)
        # segments sorted by route position; a step only looks at those overlapping its
        # window [lo, hi]: a contiguous index range, since no segment is longer than R
        order = np.argsort(arc0, kind="stable")
        seg, occ_of, arc0, arc1 = seg[order], occ_of[order], arc0[order], arc1[order]
        a, u, sl = self.seg_a[seg], self.seg_dir[seg], self.seg_len[seg]
        max_len = float((arc1 - arc0).max()) if len(seg) else 0.0
        first = np.searchsorted(arc0, lo - max_len - 1e-6, side="left")
        last = np.searchsorted(arc0, hi, side="right")
        width = np.maximum(last - first, 0)
        W = int(width.max()) if T else 0
        rows_per = max(1, 1_000_000 // max(W, 1))
        for c0 in range(0, T if W else 0, rows_per):
            c1 = min(T, c0 + rows_per)
            idx = first[c0:c1, None] + np.arange(W)[None, :]
            valid = idx < last[c0:c1, None]
            idx = np.minimum(idx, len(seg) - 1)
            valid &= arc1[idx] >= lo[c0:c1, None]
            p = xy[c0:c1]
            rx = p[:, 0:1] - a[idx, 0]
            ry = p[:, 1:2] - a[idx, 1]
            ux, uy = u[idx, 0], u[idx, 1]
            t = np.clip(rx * ux + ry * uy, 0.0, sl[idx])
            qx = rx - ux * t
            qy = ry - uy * t
            d2 = np.where(valid, qx * qx + qy * qy, np.inf)
            jj = d2.argmin(axis=1)
            rows = np.arange(c1 - c0)
            dbest = d2[rows, jj]
            ok = np.isfinite(dbest)
            best_seg[c0:c1] = np.where(ok, idx[rows, jj], -1)
            best_d[c0:c1] = np.sqrt(dbest)
            best_t[c0:c1] = t[rows, jj]
        found = best_seg >= 0
        j = np.where(found, best_seg, 0)
        g = seg[j]
        edge = np.where(found, self.seg_edge[g], -1).astype(np.int32)
        lane = np.where(found, self.seg_lane[g], -1).astype(np.int32)
        occ_step = np.where(found, occ_of[j], -1).astype(np.int32)
        frac = best_t / self.seg_len[g]
        arc = np.where(found, arc0[j] + frac * (arc1[j] - arc0[j]), 0.0).astype(np.float32)
        return MatchResult(route=[int(e) for e in route_arr], edge_per_step=edge,
                           lane_per_step=lane, dist_per_step=best_d.astype(np.float32),
                           ok=True, reason=reason, occ_per_step=occ_step, arc_per_step=arc)


def _cut_cycles(route: list[int], occ: list[int]) -> tuple[list[int], list[int]]:
    """Remove cycles ``route[i] == route[j]`` (i < j) with no observation on ``i+1 .. j``."""
    route = list(route)
    occ = list(occ)
    changed = True
    while changed:
        changed = False
        last_seen: dict[int, int] = {}
        observed = np.zeros(len(route) + 1, dtype=np.int64)
        for o in occ:
            observed[o + 1] += 1
        cum = np.cumsum(observed)  # cum[k] = number of obs on route[:k]
        for j, e in enumerate(route):
            i = last_seen.get(e)
            if i is not None and cum[j + 1] - cum[i + 1] == 0:
                # no observation on route[i+1 .. j]: drop them
                route = route[:i + 1] + route[j + 1:]
                occ = [o if o <= i else o - (j - i) for o in occ]
                changed = True
                break
            last_seen[e] = j
    return route, occ
