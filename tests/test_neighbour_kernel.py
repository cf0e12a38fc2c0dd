"""The compiled neighbour search and edge features (``neighbours`` / ``edge_attr`` of
``lasil_pyg/scene/_frame_kernel.c``) against the documented rule and the KD-tree path.

The rule (``lasil_pyg.scene.graph``): per target, in order, its self loop, then the
``max_neighbors`` other agents of least distance ``sqrt(dx * dx + dy * dy)`` (float64) within
``radius``, by increasing (distance, source index); scenes of a batch never linked. A brute
force over all pairs is the reference (also of tests/test_scene_speed_equivalence.py and
tests/test_sim_speed_equivalence.py); the KD-tree path (``LASIL_PYG_PURE_SCENE=1``) must give
the same edges, ties included. Tests of the compiled module skip when it is not built.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lasil_pyg.scene import graph
from lasil_pyg.scene.gathers import PURE_SCENE_ENV
from lasil_pyg.scene.kernel import _KERNEL as K  # the compiled module, None when not built

needs_kernel = pytest.mark.skipif(
    K is None, reason="lasil_pyg.scene._frame_kernel is not built (no C compiler "
    "when the package was installed; `python setup.py build_ext --inplace` builds it)")


def brute_force(pos: np.ndarray, batch: np.ndarray | None, radius: float, m: int,
                self_loop: bool) -> np.ndarray:
    """[2, E] edges of the rule, from all N x N distances (the KD-tree path's batch shift)."""
    pos = pos.astype(np.float64).copy()
    n = len(pos)
    if batch is not None and n:
        span = float(pos[:, 0].max() - pos[:, 0].min()) + 4.0 * radius + 10.0
        pos[:, 0] += batch.astype(np.float64) * span
    src, dst = [], []
    for i in range(n):
        if self_loop:
            src.append(i)
            dst.append(i)
        dx, dy = pos[i, 0] - pos[:, 0], pos[i, 1] - pos[:, 1]
        d = np.sqrt(dx * dx + dy * dy)
        ok = np.flatnonzero((d <= radius) & (np.arange(n) != i))
        ok = ok[np.lexsort((ok, d[ok]))][:m]
        src += ok.tolist()
        dst += [i] * len(ok)
    return np.array([src, dst], dtype=np.int64).reshape(2, -1)


def _graph(monkeypatch, pure: bool, pos, batch, radius, m, self_loop) -> torch.Tensor:
    with monkeypatch.context() as mp:
        mp.setenv(PURE_SCENE_ENV, "1" if pure else "0")
        return graph.neighbour_graph(torch.as_tensor(pos), radius, m, self_loop,
                                     batch=None if batch is None else torch.as_tensor(batch))


@needs_kernel
@pytest.mark.parametrize("seed", range(6))
def test_grid_search_is_the_rule_and_the_kdtree(monkeypatch, seed):
    rng = np.random.default_rng(seed)
    for _ in range(12):
        n = int(rng.integers(1, 300))
        radius = float(rng.choice([0.5, 5.0, 20.0, 150.0]))
        m = int(rng.integers(0, 9))
        self_loop = bool(rng.random() < 0.8)
        pos = rng.uniform(-300, 300, (n, 2)) * rng.choice([1.0, 0.05])  # sparse / dense
        batch = np.sort(rng.integers(0, 4, n)) if rng.random() < 0.5 else None
        want = brute_force(pos, batch, radius, m, self_loop)
        got = _graph(monkeypatch, False, pos, batch, radius, m, self_loop)
        tree = _graph(monkeypatch, True, pos, batch, radius, m, self_loop)
        assert got.dtype == torch.int64
        np.testing.assert_array_equal(got.numpy(), want)
        np.testing.assert_array_equal(tree.numpy(), want)


@needs_kernel
@given(st.lists(st.tuples(st.integers(-6, 6), st.integers(-6, 6)), min_size=1, max_size=60),
       st.sampled_from([0.0, 1.0, 1.5, 2.0, 3.0]), st.integers(0, 7), st.booleans(),
       st.booleans())
@settings(max_examples=150, deadline=None)
def test_lattice_ties_and_duplicates_break_by_source_index(points, radius, m, self_loop,
                                                           batched):
    """Integer lattices: many equal distances (and duplicate points at distance 0), exactly
    on the radius too; the grid keeps the rule's order wherever ties straddle the cap."""
    pos = np.array(points, dtype=np.float64) * 1.0
    batch = (np.arange(len(pos)) * 3 // len(pos)).astype(np.int64) if batched else None
    want = brute_force(pos, batch, radius, m, self_loop)
    got = graph._grid_edges(K, torch.from_numpy(pos), None if batch is None
                            else torch.from_numpy(batch), radius, m, self_loop)
    np.testing.assert_array_equal(got.numpy(), want)
    np.testing.assert_array_equal(graph._kdtree_edges(pos, batch, radius, m, self_loop), want)


@given(st.lists(st.tuples(st.integers(-5, 5), st.integers(-5, 5)), min_size=1, max_size=50),
       st.sampled_from([0.0, 1.0, 2.0, 3.0]), st.integers(0, 7), st.booleans())
@settings(max_examples=100, deadline=None)
def test_kdtree_path_is_the_rule_with_ties(points, radius, m, self_loop):
    """The KD-tree path alone (it runs where the kernel is not built): lattice ties,
    duplicates and ties at the cap, resolved as the rule says."""
    pos = np.array(points, dtype=np.float64)
    np.testing.assert_array_equal(graph._kdtree_edges(pos, None, radius, m, self_loop),
                                  brute_force(pos, None, radius, m, self_loop))


@needs_kernel
def test_grid_search_far_outliers_and_lines(monkeypatch):
    """A far outlier (the columns widen instead of numbering ~1e9) and every point on one
    vertical line (one long column): still the rule."""
    rng = np.random.default_rng(3)
    pos = np.concatenate([rng.uniform(0, 100, (200, 2)), [[1e9, -1e9], [-1e12, 5.0]]])
    np.testing.assert_array_equal(graph._grid_edges(K, torch.from_numpy(pos), None, 20.0, 6,
                                                    True).numpy(),
                                  brute_force(pos, None, 20.0, 6, True))
    line = np.stack([np.zeros(300), rng.uniform(0, 500, 300)], 1)
    np.testing.assert_array_equal(graph._grid_edges(K, torch.from_numpy(line), None, 8.0, 4,
                                                    False).numpy(),
                                  brute_force(line, None, 8.0, 4, False))


@needs_kernel
def test_grid_search_declines_what_it_cannot_search():
    pos = np.zeros((4, 2))
    out = np.empty(4 * 7, np.int64)
    bad = pos.copy()
    bad[2, 1] = np.nan
    assert K.neighbours(bad, None, 20.0, 6, True, out, out.copy()) is None
    assert K.neighbours(pos, None, -1.0, 6, True, out, out.copy()) is None
    assert K.neighbours(pos, None, float("inf"), 6, True, out, out.copy()) is None
    with pytest.raises(ValueError, match="out_src"):
        K.neighbours(pos, None, 20.0, 6, True, out[:5], out.copy())
    with pytest.raises(ValueError, match="float"):
        K.neighbours(pos.astype(np.float32), None, 20.0, 6, True, out, out.copy())
    # neighbour_graph then falls back to the KD-tree, which names the problem as before
    # (build_scene never gets there: it refuses non-finite inputs first)
    with pytest.raises(ValueError, match="finite"):
        graph.neighbour_graph(torch.from_numpy(bad), 20.0, 6)


@needs_kernel
def test_empty_and_single_scenes():
    assert graph._grid_edges(K, torch.zeros(0, 2, dtype=torch.float64), None, 20.0, 6,
                             True).shape == (2, 0)
    np.testing.assert_array_equal(graph._grid_edges(K, torch.zeros(1, 2), None, 20.0, 6,
                                                    True).numpy(), [[0], [0]])


@needs_kernel
@pytest.mark.parametrize("with_heading", [False, True])
def test_edge_features_kernel_bit_for_bit(monkeypatch, with_heading):
    g = torch.Generator().manual_seed(1)
    origin = torch.rand(400, 2, generator=g, dtype=torch.float64) * 500 - 250
    heading = torch.nn.functional.normalize(torch.randn(400, 2, generator=g,
                                                        dtype=torch.float64), dim=1)
    heading[:3] = torch.tensor([[1.0, 0.0], [-0.0, 1.0], [0.0, -1.0]], dtype=torch.float64)
    ei = graph.neighbour_graph(origin, 40.0, 6)
    out = {}
    for pure in ("1", "0"):
        with monkeypatch.context() as mp:
            mp.setenv(PURE_SCENE_ENV, pure)
            out[pure] = graph.edge_features(origin, heading, ei, with_heading,
                                            dtype=torch.float32)
    assert out["0"].shape == (ei.shape[1], 4 if with_heading else 2)
    assert torch.equal(out["0"].view(torch.int32), out["1"].view(torch.int32))
    with pytest.raises(ValueError, match="outside"):
        K.edge_attr(origin.numpy(), heading.numpy(), np.array([0, 400]),
                                np.array([0, 1]), np.empty((2, 2), np.float32))
