"""The leader search's and the collision proxy's speed-ups (gathers and column arithmetic on
the compact present-point arrays instead of 2-D fancy indexing into [T, A, 2] and reductions
over a length-2 axis) give bit-identical results, exact gap ties included.

The replaced functions are kept below verbatim (only renamed, module names qualified) and
compared on random scenes, on lanes of vehicles at equal spacing (many exact ties) and on
degenerate inputs.
"""

from __future__ import annotations

import numpy as np
import pytest

from lasil_pyg import metrics as M
from lasil_pyg.features import VEHICLE_LENGTH_M, VEHICLE_WIDTH_M


def _same_step_pairs_reference(pos: np.ndarray, radius: float, k: int | None = None):
    """Pairs of present agent-steps closer than ``radius`` m at the same step.

    A KD-tree over ``(x, y, t * 1e6)`` keeps different steps apart, so all steps are
    searched at once. With ``k``, only each agent-step's ``k`` nearest others (within
    ``radius``) are paired (bounded cost in dense traffic). Returns ``(t, i, j)`` int
    arrays with ``i < j`` (possibly repeated with ``k``).
    """
    from scipy.spatial import cKDTree

    m = M.present(pos)
    t, a = np.nonzero(m)
    if len(t) < 2:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    pts = np.concatenate([pos[t, a], (t * 1e6)[:, None]], axis=1)
    tree = cKDTree(pts)
    if k is not None:
        d, nb = tree.query(pts, k=min(k + 1, len(pts)), distance_upper_bound=radius)
        src = np.broadcast_to(np.arange(len(pts))[:, None], nb.shape)
        ok = np.isfinite(d) & (nb != src) & (nb < len(pts))
        pairs = np.stack([src[ok], nb[ok]], axis=1)
    else:
        pairs = tree.query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    i, j = a[pairs[:, 0]], a[pairs[:, 1]]
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    return t[pairs[:, 0]], lo, hi


def _leaders_reference(pos: np.ndarray, vtype: np.ndarray | None = None, max_gap: float = 80.0,
            lateral_tol: float = 1.0, n_candidates: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Leader of every agent-step and the bumper-to-bumper gap (m) to it.

    The leader of ``i`` is the nearest present agent ``j`` ahead along ``i``'s heading
    (:func:`headings`; longitudinal offset > 0) whose lateral offset is below the sum of the
    half widths plus ``lateral_tol`` and whose heading is within 45° of ``i``'s, with a gap
    below ``max_gap``. The gap is the longitudinal offset minus the two half lengths
    (``features.VEHICLE_LENGTH_M``; cars when ``vtype [A]`` is not given). Candidates are
    each agent's ``n_candidates`` nearest others at the same step.

    Returns ``(gap [T, A] float, NaN without leader; leader [T, A] int, -1 without)``.
    """
    T, A = pos.shape[:2]
    vt = np.zeros(A, dtype=np.int64) if vtype is None else np.asarray(vtype, dtype=np.int64)
    half_len = np.asarray(VEHICLE_LENGTH_M)[vt] / 2
    half_wid = np.asarray(VEHICLE_WIDTH_M)[vt] / 2
    h = M.headings(pos)
    t, i, j = _same_step_pairs_reference(pos, max_gap + 2 * max(VEHICLE_LENGTH_M), k=n_candidates)
    # both directions of every pair: follower f, candidate leader l
    t, f, l = np.concatenate([t, t]), np.concatenate([i, j]), np.concatenate([j, i])
    hf, hl = h[t, f], h[t, l]
    rel = pos[t, l] - pos[t, f]
    lon = (rel * hf).sum(-1)
    lat = np.abs(rel[:, 0] * hf[:, 1] - rel[:, 1] * hf[:, 0])
    gap = lon - half_len[f] - half_len[l]
    ok = ((lon > 0) & (lat < half_wid[f] + half_wid[l] + lateral_tol)
          & ((hf * hl).sum(-1) > np.cos(np.pi / 4)) & (gap < max_gap))
    t, f, l, gap = t[ok], f[ok], l[ok], gap[ok]
    out_gap = np.full((T, A), np.nan)
    out_lead = np.full((T, A), -1, dtype=np.int64)
    if len(t):
        # nearest candidate per (t, f): sort by key then gap, keep the first of each key
        key = t * A + f
        order = np.lexsort((gap, key))
        first = np.ones(len(order), dtype=bool)
        first[1:] = key[order][1:] != key[order][:-1]
        sel = order[first]
        out_gap[t[sel], f[sel]] = gap[sel]
        out_lead[t[sel], f[sel]] = l[sel]
    return out_gap, out_lead


def _collision_rate_reference(pos: np.ndarray, vtype: np.ndarray | None = None) -> dict[str, float]:
    """Collision proxy: overlap of oriented vehicle boxes, evaluated independently per step.

    Boxes use ``features.VEHICLE_LENGTH_M / VEHICLE_WIDTH_M`` of ``vtype [A]`` (cars when not
    given), centred on the position, oriented along :func:`headings`. Two boxes collide when no
    separating axis exists among their 4 edge normals (SAT). Not sticky: an agent counts at the
    steps it overlaps another only.

    Returns ``rate`` (share of present agent-steps that overlap some other box),
    ``pairs_per_step`` (mean number of overlapping pairs per step with anyone present) and
    ``vehicles`` (share of agents involved at least once).
    """
    T, A = pos.shape[:2]
    vt = np.zeros(A, dtype=np.int64) if vtype is None else np.asarray(vtype, dtype=np.int64)
    hl = np.asarray(VEHICLE_LENGTH_M)[vt] / 2
    hw = np.asarray(VEHICLE_WIDTH_M)[vt] / 2
    h = M.headings(pos)
    m = M.present(pos) & M.present(h)
    masked = np.where(m[..., None], pos, np.nan)
    ti, ii, jj = _same_step_pairs_reference(masked, 2 * float(np.hypot(hl, hw).max()) if A else 1.0)
    hit = np.zeros((T, A), dtype=bool)
    n_pairs = 0
    if len(ti):
        hi, hj = h[ti, ii], h[ti, jj]
        ci = M._box_corners(pos[ti, ii], hi, hl[ii], hw[ii])  # [n, 4, 2]
        cj = M._box_corners(pos[ti, jj], hj, hl[jj], hw[jj])
        axes = np.stack([hi, np.stack([-hi[:, 1], hi[:, 0]], -1),
                         hj, np.stack([-hj[:, 1], hj[:, 0]], -1)], axis=1)  # [n, 4, 2]
        pi = np.einsum("nkd,nad->nak", ci, axes)  # [n, axis, corner]
        pj = np.einsum("nkd,nad->nak", cj, axes)
        sep = (pi.max(-1) < pj.min(-1)) | (pj.max(-1) < pi.min(-1))
        coll = ~sep.any(axis=1)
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


def _assert_same(pos, vtype=None, **kw):
    gap, lead = M.leaders(pos, vtype, **kw)
    ref_gap, ref_lead = _leaders_reference(pos, vtype, **kw)
    assert gap.tobytes() == ref_gap.tobytes()
    np.testing.assert_array_equal(lead, ref_lead)
    return gap, lead


def _moving(rng, T, A, spread, present_share=0.8):
    """[T, A, 2] vehicles moving at random headings, with gaps in presence."""
    start = rng.uniform(0, spread, (A, 2))
    vel = rng.normal(0, 8.0, (A, 2)) * 0.4
    pos = start + np.arange(T)[:, None, None] * vel + rng.normal(0, 0.05, (T, A, 2))
    pos[rng.random((T, A)) > present_share] = np.nan
    return pos


@pytest.mark.parametrize("seed", range(6))
def test_random_scenes(seed):
    rng = np.random.default_rng(seed)
    T, A = int(rng.integers(2, 40)), int(rng.integers(2, 60))
    pos = _moving(rng, T, A, spread=float(rng.choice([30.0, 150.0, 600.0])))
    vtype = rng.integers(0, len(VEHICLE_LENGTH_M), A)
    gap, _ = _assert_same(pos, vtype)
    _assert_same(pos, None, max_gap=30.0, lateral_tol=0.5, n_candidates=3)
    assert np.isfinite(gap).any() or A < 3  # the comparison is not vacuous


def test_platoons_with_exact_ties():
    """Two identical lanes side by side and vehicles at equal spacing: a follower's two
    candidate leaders often sit at exactly the same gap; the same one must be chosen."""
    T, n = 12, 10
    x = np.arange(n) * 9.0
    lane = np.stack([x, np.zeros(n)], axis=1)
    twin = lane + [0.0, 0.6]  # within the lateral tolerance: equal-gap candidates
    base = np.concatenate([lane, twin, lane[::-1]])  # a duplicate lane in reverse order
    pos = base[None] + np.arange(T)[:, None, None] * np.array([2.0, 0.0])
    gap, lead = _assert_same(pos)
    assert np.isfinite(gap).sum() > T * n


def test_degenerate_inputs():
    for pos in (np.full((5, 3, 2), np.nan), np.zeros((3, 0, 2)),
                np.array([[[0.0, 0.0], [np.nan, np.nan]]] * 4)):
        gap, lead = _assert_same(pos)
        assert np.isnan(gap).all() and (lead == -1).all()
    # no steps at all: the reference's heading look-back raised IndexError; now empty
    gap, lead = M.leaders(np.zeros((0, 4, 2)))
    assert gap.shape == lead.shape == (0, 4)


def test_present_equals_the_reduction_over_the_last_axis():
    rng = np.random.default_rng(0)
    vals = np.array([0.0, 1.5, np.nan, np.inf, -np.inf])
    for shape in ((7, 5, 2), (3, 2), (2,), (0, 4, 2), (4, 3, 3), (6, 1)):
        pos = rng.choice(vals, size=shape)
        np.testing.assert_array_equal(M.present(pos), np.isfinite(pos).all(axis=-1))
    assert M.present([[0.0, 1.0], [np.nan, 2.0]]).tolist() == [True, False]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_norm_is_linalg_norm_bit_for_bit(dtype):
    rng = np.random.default_rng(1)
    for shape in ((50, 40, 2), (7, 2), (0, 2), (5, 3), (4, 6, 1)):
        v = (rng.normal(0, 30, shape) * rng.choice([1e-8, 1.0, 1e6], shape)).astype(dtype)
        v.flat[::7] = np.nan
        v.flat[::11] = np.inf
        assert M._norm(v).tobytes() == np.linalg.norm(v, axis=-1).tobytes()


@pytest.mark.parametrize("seed", range(5))
def test_collision_rate_random_and_dense_scenes(seed):
    rng = np.random.default_rng(10 + seed)
    T, A = int(rng.integers(2, 30)), int(rng.integers(2, 50))
    pos = _moving(rng, T, A, spread=float(rng.choice([8.0, 25.0, 200.0])))
    vtype = rng.integers(0, len(VEHICLE_LENGTH_M), A)
    for vt in (vtype, None):
        got, ref = M.collision_rate(pos, vt), _collision_rate_reference(pos, vt)
        assert got.keys() == ref.keys()
        for k in got:
            assert np.array_equal(got[k], ref[k], equal_nan=True), k
    if seed == 0:  # dense enough that boxes overlap: the comparison is not vacuous
        assert M.collision_rate(pos, vtype)["rate"] > 0


def test_collision_rate_degenerate():
    for pos in (np.full((4, 3, 2), np.nan), np.zeros((3, 0, 2)), np.zeros((2, 1, 2))):
        got, ref = M.collision_rate(pos), _collision_rate_reference(pos)
        for k in got:
            assert np.array_equal(got[k], ref[k], equal_nan=True), k


def test_box_projections_and_extremes_bit_for_bit():
    rng = np.random.default_rng(3)
    corners = rng.normal(0, 50, (500, 4, 2)) * rng.choice([1e-6, 1.0, 1e4], (500, 4, 2))
    axes = rng.normal(0, 1, (500, 4, 2))
    proj = M._project(corners, axes)
    assert proj.tobytes() == np.einsum("nkd,nad->nak", corners, axes).tobytes()
    proj.flat[::13] = np.nan  # NaN propagates as in the reductions
    assert M._max4(proj).tobytes() == proj.max(-1).tobytes()
    assert M._min4(proj).tobytes() == proj.min(-1).tobytes()
