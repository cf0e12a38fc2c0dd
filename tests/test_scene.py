"""Scene graphs: frames, features, masks, neighbour graph, invariances, reframe."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch
from torch_geometric.loader import DataLoader

from lasil_pyg.features import LAYOUT, LIGHT_GREEN, LIGHT_NONE, LIGHT_RED
from lasil_pyg.scene import (
    SceneConfig,
    build_scene,
    frame_to_world,
    neighbour_graph,
    reframe,
    scene_from_period,
    world_to_frame,
)

ATTRS = ("past", "past_mask", "ctx", "future", "future_mask", "origin", "heading", "agent",
         "vtype", "edge_index", "edge_attr")


def random_arrays(n: int = 30, seed: int = 0, cfg: SceneConfig | None = None, extent=40.0):
    """World-frame arrays of a random scene: agents moving in random directions."""
    cfg = cfg or SceneConfig()
    rng = np.random.default_rng(seed)
    P, F, W = cfg.n_past, cfg.n_future, cfg.n_waypoints
    cur = rng.uniform(-extent, extent, (n, 2))
    ang = rng.uniform(-math.pi, math.pi, n)
    vel = rng.uniform(2, 12, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    t_p = np.arange(-P + 1, 1) * 0.4
    t_f = np.arange(1, F + 1) * 0.4
    past = cur[:, None] + t_p[None, :, None] * vel[:, None] + rng.normal(0, 0.1, (n, P, 2))
    past[:, -1] = cur
    fut = cur[:, None] + t_f[None, :, None] * vel[:, None]
    start = rng.integers(0, P, n)  # agents entered at different times
    pmask = np.arange(P)[None] >= start[:, None]
    fmask = np.arange(F)[None] < rng.integers(1, F + 1, n)[:, None]
    s = np.arange(1, W + 1) * cfg.waypoint_spacing
    wdir = np.stack([np.cos(ang + 0.2), np.sin(ang + 0.2)], 1)
    wp = cur[:, None] + s[None, :, None] * wdir[:, None]
    width = rng.uniform(3, 10, (n, W))
    dest = cur + 150.0 * wdir
    light = np.zeros((n, 4), np.float32)
    light[:, 0] = rng.integers(0, 3, n)
    lit = light[:, 0] != LIGHT_NONE
    light[lit, 1:] = rng.uniform(0, 30, (lit.sum(), 3))
    return dict(past_world=past, past_mask=pmask, vtype=rng.integers(0, 6, n), dest_world=dest,
                waypoints_world=wp, waypoint_width=width, light_state=light, future_world=fut,
                future_mask=fmask)


def transform(arr: dict, theta: float, shift) -> dict:
    """Rotate every world position by theta about 0, then translate by shift."""
    R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    out = dict(arr)
    for k in ("past_world", "dest_world", "waypoints_world", "future_world"):
        out[k] = arr[k] @ R.T + np.asarray(shift)
    return out


def build(arr: dict, cfg: SceneConfig | None = None, **kw):
    a = dict(arr)
    fut, fm = a.pop("future_world"), a.pop("future_mask")
    return build_scene(cfg=cfg or SceneConfig(), future_world=fut, future_mask=fm, **a, **kw)


def edge_set(d) -> set:
    return set(map(tuple, d.edge_index.t().tolist()))


# ----------------------------------------------------------------------------- config
def test_config_layout_and_validation():
    cfg = SceneConfig(n_past=8, n_future=5, n_waypoints=12, edge_heading=True)
    lay = cfg.layout
    assert (lay.n_past, lay.n_future, lay.n_waypoints, lay.edge_dim) == (8, 5, 12, 4)
    assert SceneConfig().layout == LAYOUT
    for bad in (dict(n_past=1), dict(radius=-1.0), dict(max_neighbors=-1),
                dict(origin_noise_std=-0.1), dict(waypoint_spacing=0.0), dict(n_waypoints=0)):
        with pytest.raises(ValueError, match="SceneConfig"):
            SceneConfig(**bad)


def test_frame_roundtrip_and_convention():
    g = torch.Generator().manual_seed(0)
    origin = torch.randn(5, 2, generator=g) * 100
    ang = torch.rand(5, generator=g) * 6.28
    heading = torch.stack([ang.cos(), ang.sin()], 1)
    pts = torch.randn(5, 7, 2, generator=g, dtype=torch.float64) * 50
    f = world_to_frame(pts, origin.double(), heading.double())
    assert torch.allclose(frame_to_world(f, origin.double(), heading.double()), pts)
    # the heading direction maps to +x, and sample dims broadcast
    ahead = origin + 3 * heading
    assert torch.allclose(world_to_frame(ahead, origin, heading),
                          torch.tensor([3.0, 0.0]).expand(5, 2), atol=1e-4)
    s = torch.randn(4, 5, 7, 2, dtype=torch.float64)
    assert torch.allclose(frame_to_world(s, origin.double(), heading.double())[2],
                          frame_to_world(s[2], origin.double(), heading.double()))


# --------------------------------------------------------------------- from the cache
def test_scene_from_period_shapes_and_frame(toy):
    period, _ = toy
    step = 120
    d = scene_from_period(period, step, SceneConfig())
    veh = period.active_at(step)
    n = len(veh)
    assert d.num_nodes == n > 5
    assert d.past.shape == (n, 10, 2) and d.past_mask.shape == (n, 10)
    assert d.ctx.shape == (n, LAYOUT.ctx_dim) and d.future.shape == (n, 10, 2)
    assert d.edge_attr.shape == (d.edge_index.shape[1], 2)
    assert all(d[a].dtype == torch.float32 for a in ("past", "ctx", "future", "edge_attr"))
    assert torch.equal(d.agent, torch.as_tensor(veh))
    # noise 0: origin = current position, current past = (0, 0)
    cur, _ = period.point_index(veh, np.array([step]))
    assert np.allclose(d.origin.numpy(), period.pos[cur[:, 0]], atol=1e-4)
    assert torch.allclose(d.past[:, -1], torch.zeros(n, 2))
    # straight road driven in +x with destination ahead: heading (1, 0)
    assert torch.allclose(d.heading, torch.tensor([1.0, 0.0]).expand(n, 2), atol=1e-5)
    sl = LAYOUT.ctx_slices
    dest = d.ctx[:, sl["destination"]]
    assert (dest[:, 0] > 0).all()
    assert torch.allclose(dest[:, 1], torch.zeros(n), atol=1e-4)
    # waypoints ordered along the route ahead, 3 m apart (until the route's end)
    wp = d.ctx[:, sl["waypoints"]].view(n, 30, 3)
    dx = wp[:, 1:, 0] - wp[:, :-1, 0]
    assert ((dx > -1e-4) & (dx < 3.0 + 1e-3)).all()
    assert (dx[:, 0] > 2.9).sum() >= n - 1  # clamping only near the route's end
    assert (wp[:, 0, 0] > 0).all()
    assert torch.allclose(wp[..., 2], torch.full((n, 30), 7.0))
    # the future moves ahead, the past lies behind
    assert (d.future[d.future_mask][:, 0] > 0).all()
    assert (d.past[:, :-1][d.past_mask[:, :-1]][:, 0] < 0).all()
    # type one-hot matches vtype
    assert torch.equal(d.ctx[:, sl["type"]].argmax(1), d.vtype)
    assert torch.allclose(d.ctx[:, sl["type"]].sum(1), torch.ones(n))


def test_scene_from_period_lights(toy):
    period, _ = toy
    sl = LAYOUT.ctx_slices["light"]
    for step, code in ((170, LIGHT_GREEN), (100, LIGHT_RED)):  # 60 s cycle, 30 s green
        d = scene_from_period(period, step, SceneConfig())
        on_lit = d.origin[:, 0] < 199.0  # edge 0 (x < 200) is lit
        assert 0 < int(on_lit.sum()) < d.num_nodes
        light = d.ctx[:, sl]
        assert torch.all(light[on_lit, code] == 1)
        assert torch.allclose(light[on_lit, 4], torch.full((int(on_lit.sum()),), 60.0))
        assert torch.all(light[~on_lit, LIGHT_NONE] == 1)
        assert torch.all(light[~on_lit, 3:] == 0)


def test_scene_from_period_masks_subset_crop(toy):
    period, _ = toy
    step = 120
    veh = period.active_at(step)
    d = scene_from_period(period, step, SceneConfig())
    rel = step - period.first_step[veh]
    # an agent that entered k steps ago has k + 1 valid past entries
    assert np.array_equal(d.past_mask.sum(1).numpy(), np.minimum(rel + 1, 10))
    left = period.last_step[veh] - step
    assert np.array_equal(d.future_mask.sum(1).numpy(), np.minimum(left, 10))
    assert torch.all(d.past[~d.past_mask] == 0) and torch.all(d.future[~d.future_mask] == 0)
    sub = scene_from_period(period, step, SceneConfig(), agents=veh[:3])
    assert sub.num_nodes == 3 and torch.equal(sub.agent, torch.as_tensor(veh[:3]))
    crop = scene_from_period(period, step, SceneConfig(), crop=(0.0, -10.0, 150.0, 10.0))
    assert crop.num_nodes == int((d.origin[:, 0] <= 150.0).sum())
    inactive = np.setdiff1d(np.arange(period.n_vehicles), veh)[:1]
    with pytest.raises(ValueError, match="not observed"):
        scene_from_period(period, step, SceneConfig(), agents=inactive)
    with pytest.raises(ValueError, match="outside"):
        scene_from_period(period, 10_000, SceneConfig())


def test_dataloader_batches_scenes(toy):
    period, _ = toy
    scenes = [scene_from_period(period, s, SceneConfig()) for s in (80, 120, 160)]
    batch = next(iter(DataLoader(scenes, batch_size=3)))
    assert batch.num_graphs == 3 and batch.num_nodes == sum(s.num_nodes for s in scenes)
    assert batch.edge_index.max() < batch.num_nodes
    # no edge crosses scenes
    assert torch.equal(batch.batch[batch.edge_index[0]], batch.batch[batch.edge_index[1]])


def test_origin_noise_is_reproducible():
    arr = random_arrays(20)
    cfg = SceneConfig(origin_noise_std=2.0)
    a = build(arr, cfg, generator=torch.Generator().manual_seed(3))
    b = build(arr, cfg, generator=torch.Generator().manual_seed(3))
    c = build(arr, cfg, generator=torch.Generator().manual_seed(4))
    assert torch.equal(a.ctx, b.ctx) and not torch.equal(a.ctx, c.ctx)
    shift = a.origin - torch.as_tensor(arr["past_world"][:, -1], dtype=torch.float32)
    assert 0.5 < shift.std().item() < 4.0
    # the true current position is still recoverable from the noisy frame
    cur = frame_to_world(a.past[:, -1], a.origin, a.heading)
    assert torch.allclose(cur, torch.as_tensor(arr["past_world"][:, -1]).float(), atol=1e-3)


# ----------------------------------------------------------------------- invariances
@pytest.mark.parametrize("edge_heading", [False, True])
def test_rigid_motion_invariance(edge_heading):
    cfg = SceneConfig(edge_heading=edge_heading)
    arr = random_arrays(60, seed=1)
    a = build(arr, cfg)
    b = build(transform(arr, 1.234, (812.5, -3051.0)), cfg)
    for k in ("past", "ctx", "future", "edge_attr"):
        assert torch.allclose(a[k], b[k], atol=2e-3), k
    for k in ("past_mask", "future_mask", "edge_index", "vtype", "agent"):
        assert torch.equal(a[k], b[k]), k
    assert a.edge_index.shape[1] > a.num_nodes  # real neighbours present


def test_permutation_equivariance():
    arr = random_arrays(50, seed=2)
    perm = np.random.default_rng(0).permutation(50)
    a = build(arr)
    b = build({k: v[perm] for k, v in arr.items()})
    for k in ("past", "ctx", "future", "past_mask", "future_mask", "origin", "heading", "vtype"):
        assert torch.equal(a[k][perm], b[k]), k
    inv = torch.as_tensor(np.argsort(perm))
    ea = {(s, t): a.edge_attr[i] for i, (s, t) in enumerate(a.edge_index.t().tolist())}
    mapped = {(int(inv[s]), int(inv[t])) for s, t in ea}
    assert mapped == edge_set(b)
    for i, (s, t) in enumerate(b.edge_index.t().tolist()):
        assert torch.equal(b.edge_attr[i], ea[(perm[s], perm[t])])


# --------------------------------------------------------------------- neighbour graph
def brute_force(pos: np.ndarray, radius: float, k: int, self_loop: bool, batch=None) -> set:
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    if batch is not None:
        d[batch[:, None] != batch[None]] = np.inf
    np.fill_diagonal(d, np.inf)
    out = set()
    for i in range(len(pos)):
        order = np.argsort(d[i], kind="stable")
        out |= {(int(j), i) for j in order[:k] if d[i, j] <= radius}
        if self_loop:
            out.add((i, i))
    return out


@pytest.mark.parametrize("k,radius,self_loop", [(6, 20.0, True), (3, 10.0, False),
                                                (0, 20.0, True), (50, 15.0, True)])
def test_neighbour_graph_matches_brute_force(k, radius, self_loop):
    pos = np.random.default_rng(k).uniform(0, 100, (300, 2))
    ei = neighbour_graph(torch.as_tensor(pos), radius, k, self_loop)
    got = set(map(tuple, ei.t().tolist()))
    assert got == brute_force(pos, radius, k, self_loop)
    assert len(got) == ei.shape[1]  # no duplicates
    # grouped by target; self loop first, then neighbours by increasing distance
    assert torch.all(ei[1, 1:] >= ei[1, :-1])
    dist = torch.as_tensor(pos)[ei[0]].sub(torch.as_tensor(pos)[ei[1]]).norm(dim=1)
    same = ei[1, 1:] == ei[1, :-1]
    assert torch.all(dist[1:][same] >= dist[:-1][same] - 1e-9)
    counts = torch.bincount(ei[1], minlength=300) - int(self_loop)
    assert counts.max() <= k


def test_neighbour_graph_batched_and_deterministic():
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 60, (200, 2))
    batch = np.repeat([0, 1, 2, 3], 50)
    ei = neighbour_graph(torch.as_tensor(pos), 20.0, 6, True, batch=torch.as_tensor(batch))
    assert set(map(tuple, ei.t().tolist())) == brute_force(pos, 20.0, 6, True, batch)
    again = neighbour_graph(torch.as_tensor(pos), 20.0, 6, True, batch=torch.as_tensor(batch))
    assert torch.equal(ei, again)


def test_neighbour_graph_scales_and_handles_edge_cases():
    pos = torch.rand(10_000, 2) * 1500
    t0 = time.perf_counter()
    ei = neighbour_graph(pos, 20.0, 6, True)
    assert time.perf_counter() - t0 < 5.0  # KD-tree: ~20 ms here; dense N x N would not be
    assert ei.shape[1] <= 7 * 10_000
    assert neighbour_graph(torch.zeros(0, 2), 20.0, 6, True).shape == (2, 0)
    one = neighbour_graph(torch.zeros(1, 2), 20.0, 6, True)
    assert one.tolist() == [[0], [0]]
    # coincident agents are neighbours of each other, never a second self loop
    dup = neighbour_graph(torch.zeros(3, 2), 20.0, 6, False)
    assert set(map(tuple, dup.t().tolist())) == {(a, b) for a in range(3) for b in range(3)
                                                 if a != b}


# ------------------------------------------------------------------- edge attributes
def test_edge_attr_is_source_origin_in_target_frame():
    cfg = SceneConfig(edge_heading=True)
    d = build(random_arrays(40, seed=4), cfg)
    src, dst = d.edge_index
    rel = world_to_frame(d.origin[src], d.origin[dst], d.heading[dst])
    assert torch.allclose(d.edge_attr[:, :2], rel, atol=1e-3)
    ang = torch.atan2(d.heading[:, 1], d.heading[:, 0])
    dang = ang[src] - ang[dst]
    assert torch.allclose(d.edge_attr[:, 2], dang.cos(), atol=1e-5)
    assert torch.allclose(d.edge_attr[:, 3], dang.sin(), atol=1e-5)
    loops = src == dst
    assert torch.allclose(d.edge_attr[loops], torch.tensor([0.0, 0.0, 1.0, 0.0]))


# ----------------------------------------------------------------- degenerate / errors
def test_degenerate_heading_and_masked_junk():
    arr = random_arrays(3, seed=6)
    arr["dest_world"] = arr["past_world"][:, -1] + [[0.3, 0.2], [0.0, 0.0], [0.5, 0.0]]
    arr["past_mask"][:] = True
    arr["past_world"][1, :] = arr["past_world"][1, -1]  # never moved
    arr["past_world"][2, :-1] = arr["past_world"][2, -1] + np.array([0.0, -5.0])  # came from -y
    d = build(arr)
    assert torch.allclose(d.heading[1], torch.tensor([1.0, 0.0]))
    assert torch.allclose(d.heading[2], torch.tensor([0.0, 1.0]), atol=1e-5)
    disp = arr["past_world"][0, -1] - arr["past_world"][0, -2]
    assert np.allclose(d.heading[0].numpy(), disp / np.linalg.norm(disp), atol=1e-5)
    # masked past / future entries may hold junk (NaN): ignored, zero in the scene
    arr = random_arrays(5, seed=7)
    arr["past_mask"][0, :3] = False
    arr["past_world"][0, :3] = np.nan
    arr["future_mask"][1, -1] = False
    arr["future_world"][1, -1] = np.nan
    d = build(arr)
    assert torch.isfinite(d.past).all() and torch.isfinite(d.future).all()
    assert torch.all(d.past[0, :3] == 0) and torch.all(d.future[1, -1] == 0)


def test_build_scene_errors_and_empty():
    arr = random_arrays(4)
    bad = dict(arr, past_mask=arr["past_mask"].copy())
    bad["past_mask"][2, -1] = False
    with pytest.raises(ValueError, match="current position"):
        build(bad)
    with pytest.raises(ValueError, match="waypoints_world"):
        build(dict(arr, waypoints_world=arr["waypoints_world"][:, :5]))
    with pytest.raises(ValueError, match="vtype"):
        build(dict(arr, vtype=np.array([0, 1, 2, 9])))
    with pytest.raises(ValueError, match="NaN"):
        build(dict(arr, dest_world=np.full((4, 2), np.nan)))
    empty = build({k: v[:0] for k, v in arr.items()})
    assert empty.num_nodes == 0 and empty.edge_index.shape == (2, 0)
    assert empty.ctx.shape == (0, LAYOUT.ctx_dim) and empty.past.shape == (0, 10, 2)
    batch = Batch.from_data_list([empty, build(arr)])
    assert batch.num_nodes == 4


def test_torch_inputs_keep_device_and_dtype():
    arr = {k: torch.as_tensor(v) for k, v in random_arrays(6).items()}
    d = build(arr)
    assert d.past.device == arr["past_world"].device and d.past.dtype == torch.float32
    ref = build(random_arrays(6))
    assert torch.allclose(d.ctx, ref.ctx)


# ---------------------------------------------------------------------------- reframe
def test_reframe_preserves_world_geometry(toy):
    period, _ = toy
    scenes = [scene_from_period(period, s, SceneConfig(origin_noise_std=2.0, edge_heading=True),
                                generator=torch.Generator().manual_seed(s)) for s in (90, 140)]
    batch = Batch.from_data_list(scenes)
    same = reframe(batch, 0.0)
    clean = Batch.from_data_list([scene_from_period(period, s, SceneConfig(edge_heading=True))
                                  for s in (90, 140)])
    for k in ("past", "ctx", "future", "origin", "heading"):
        assert torch.allclose(same[k], clean[k], atol=2e-3), k
    # edges are kept (they were searched with the noisy origins); attributes follow the frames
    assert torch.equal(same.edge_index, batch.edge_index)
    src, dst = same.edge_index
    rel = world_to_frame(same.origin[src], same.origin[dst], same.heading[dst])
    assert torch.allclose(same.edge_attr[:, :2], rel, atol=1e-3)
    assert torch.equal(same.batch, batch.batch) and isinstance(same, Batch)

    g = torch.Generator().manual_seed(0)
    new = reframe(batch, 2.0, generator=g)
    assert not torch.allclose(new.origin, batch.origin)
    w_old = frame_to_world(batch.past, batch.origin, batch.heading)[batch.past_mask]
    w_new = frame_to_world(new.past, new.origin, new.heading)[batch.past_mask]
    assert torch.allclose(w_old, w_new, atol=2e-3)
    for name in ("destination",):
        s = LAYOUT.ctx_slices[name]
        assert torch.allclose(frame_to_world(batch.ctx[:, s], batch.origin, batch.heading),
                              frame_to_world(new.ctx[:, s], new.origin, new.heading), atol=2e-3)
    # a replacement past (given in the old frame) ends up at the same world points
    repl = batch.past + 1.5 * batch.past_mask.unsqueeze(-1)
    aug = reframe(batch, 2.0, generator=torch.Generator().manual_seed(1), past=repl)
    w_repl = frame_to_world(repl, batch.origin, batch.heading)[batch.past_mask]
    w_aug = frame_to_world(aug.past, aug.origin, aug.heading)[batch.past_mask]
    assert torch.allclose(w_repl, w_aug, atol=2e-3)
    assert torch.all(aug.past[~batch.past_mask] == 0)
    # the original is untouched
    assert torch.equal(batch.past, Batch.from_data_list(scenes).past)


def test_neighbour_graph_torch_cluster_path(monkeypatch):
    """The torch_cluster branch (used when installed) gives the KD-tree's graph."""
    import types

    from lasil_pyg.scene import graph as scene_mod

    def knn(x, y, k, batch_x=None, batch_y=None):  # dense reference of torch_cluster.knn
        d = torch.cdist(y, x)
        if batch_x is not None:
            d[batch_y[:, None] != batch_x[None]] = float("inf")
        dist, col = d.topk(min(k, len(x)), dim=1, largest=False)
        row = torch.arange(len(y)).unsqueeze(1).expand_as(col)
        ok = torch.isfinite(dist)
        perm = torch.randperm(int(ok.sum()))  # torch_cluster promises no order
        return row[ok][perm], col[ok][perm]

    rng = np.random.default_rng(8)
    pos = torch.as_tensor(rng.uniform(0, 80, (150, 2)))
    batch = torch.as_tensor(np.repeat([0, 1, 2], 50))
    ref = neighbour_graph(pos, 20.0, 6, True, batch=batch)
    monkeypatch.setattr(scene_mod, "torch_cluster", types.SimpleNamespace(knn=knn))
    got = neighbour_graph(pos, 20.0, 6, True, batch=batch)
    assert torch.equal(got, ref)


# ------------------------------------------------------------------------ layout owner
def test_layout_blocks_pack_unpack_roundtrip():
    from lasil_pyg.scene.layout import CTX_BLOCKS, FeatureLayout

    lay = FeatureLayout(n_past=8, n_waypoints=20)
    assert tuple(lay.ctx_slices) == CTX_BLOCKS and lay.ctx_dim == 6 + 60 + 6 + 2
    n = 5
    g = torch.Generator().manual_seed(0)
    blocks = {"type": torch.rand(n, 6, generator=g), "waypoints": torch.rand(n, 20, 3, generator=g),
              "light": torch.rand(n, 6, generator=g), "destination": torch.rand(n, 2, generator=g)}
    ctx = lay.pack_ctx(**blocks)
    out = lay.unpack_ctx(ctx)
    for name, b in blocks.items():
        assert torch.equal(out[name], b), name
    # the waypoint block is waypoint-major [x0, y0, w0, x1, ...]
    assert torch.equal(ctx[:, lay.ctx_slices["waypoints"]][:, 3:6], blocks["waypoints"][:, 1])
    with pytest.raises(ValueError, match="block waypoints"):
        lay.pack_ctx(**{**blocks, "waypoints": torch.rand(n, 30, 3)})
    with pytest.raises(ValueError, match="n_waypoints=20"):
        lay.unpack_ctx(torch.zeros(n, LAYOUT.ctx_dim))


def test_inconsistent_layouts_are_rejected_at_config_time():
    from lasil_pyg.scene.layout import FeatureLayout

    for bad, msg in ((dict(n_past=1), "SceneConfig.n_past must be an integer >= 2"),
                     (dict(n_waypoints=1), "SceneConfig.n_waypoints must be an integer >= 2"),
                     (dict(n_future=0), "SceneConfig.n_future"),
                     (dict(n_past=8.5), "SceneConfig.n_past"),
                     (dict(max_neighbors=-2), "SceneConfig.max_neighbors"),
                     (dict(n_waypoints=400, waypoint_spacing=3.0), "1200 m exceeds 1000 m")):
        with pytest.raises(ValueError, match=msg):
            SceneConfig(**bad)
    for bad, msg in ((dict(n_types=5), "n_types must be 6"), (dict(version=0), "version 0"),
                     (dict(n_past=1), "FeatureLayout.n_past")):
        with pytest.raises(ValueError, match=msg):
            FeatureLayout(**bad)
    cfg = SceneConfig(n_future=5)
    cfg.check_plan_length(5)
    with pytest.raises(ValueError, match="n_plan = 10 but SceneConfig.n_future = 5"):
        cfg.check_plan_length(10)
    # a stored layout: sizes compared where stored, the version always
    lay = SceneConfig(n_past=8).layout
    lay.check_compatible({"version": 1}, "cache")
    with pytest.raises(ValueError, match="n_past: stored 10 vs expected 8"):
        lay.check_compatible(LAYOUT.to_dict(), "checkpoint")
    with pytest.raises(ValueError, match="version: stored None"):
        lay.check_compatible({}, "checkpoint")


def test_non_default_layout_scenes_and_reframe(toy):
    from lasil_pyg.scene.layout import FeatureLayout

    period, _ = toy
    cfg = SceneConfig(n_past=8, n_waypoints=20, max_neighbors=4)
    d = scene_from_period(period, 120, cfg)
    n = d.num_nodes
    assert d.past.shape == (n, 8, 2) and d.ctx.shape == (n, cfg.layout.ctx_dim)
    assert int(torch.bincount(d.edge_index[1], minlength=n).max()) <= 5  # 4 + self loop
    assert FeatureLayout.of_scene(d) == cfg.layout
    ref = scene_from_period(period, 120, SceneConfig())
    # the first 20 waypoints and every other block are the default layout's
    a, b = cfg.layout.unpack_ctx(d.ctx), LAYOUT.unpack_ctx(ref.ctx)
    assert torch.equal(a["waypoints"], b["waypoints"][:, :20])
    for name in ("type", "light", "destination"):
        assert torch.equal(a[name], b[name])
    assert torch.equal(d.past, ref.past[:, 2:])
    batch = Batch.from_data_list([d, scene_from_period(period, 121, cfg)])
    out = reframe(batch, 0.0)
    assert torch.allclose(out.ctx, batch.ctx, atol=1e-4)
    with pytest.raises(ValueError, match="context width"):
        FeatureLayout.of_scene(type("S", (), {"ctx": torch.zeros(1, 15), "past": d.past,
                                              "future": d.future, "edge_attr": d.edge_attr}))


def test_normalise_scene_transform_is_the_network_input(toy):
    from lasil_pyg.models.egat import scene_edge_inputs, scene_node_inputs
    from lasil_pyg.scene import NormaliseScene

    period, _ = toy
    cfg = SceneConfig(n_past=8, n_waypoints=20)
    d = scene_from_period(period, 120, cfg)
    t = NormaliseScene(cfg.layout)(d.clone())
    assert torch.equal(t.x, scene_node_inputs(d, layout=cfg.layout))
    assert torch.equal(t.edge_input, scene_edge_inputs(d.edge_attr))
    assert torch.equal(NormaliseScene()(d.clone()).x, t.x)  # layout read from the shapes
    assert torch.equal(t.ctx, d.ctx)  # the scene stays in SI units
