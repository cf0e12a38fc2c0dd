"""The simulator's speed-ups (issue 14) compute what the straightforward forms computed.

Each reference below is the implementation the optimised function replaced, kept verbatim
(only renamed); the tests compare them on random inputs, bit for bit where the float
operations are the same and to float tolerance where only a summation order changed.
"""

from __future__ import annotations

import pytest
import torch

from lasil_pyg.sim.postprocess import _INSET_M, project_to_corridor


def _project_to_corridor_reference(points, centre, width):
    """project_to_corridor before issue 14: dense [N, K, S, 2] tensors over all segments."""
    if points.shape[0] == 0:
        return points
    n, c = centre.shape[0], centre.shape[1]
    if c == 1:
        a = centre
        q = a.expand(n, points.shape[1], 2)
        half = (width[:, :1] / 2).expand(n, points.shape[1])
    else:
        a, b = centre[:, :-1], centre[:, 1:]
        ab = b - a
        len2 = (ab * ab).sum(-1).clamp_min(1e-12)
        ap = points[:, :, None, :] - a[:, None, :, :]
        t = ((ap * ab[:, None]).sum(-1) / len2[:, None]).clamp(0.0, 1.0)
        foot = a[:, None] + t[..., None] * ab[:, None]
        d2 = (points[:, :, None, :] - foot).square().sum(-1)
        best = d2.argmin(dim=-1, keepdim=True)
        q = foot.gather(2, best[..., None].expand(-1, -1, -1, 2)).squeeze(2)
        tb = t.gather(2, best).squeeze(2)
        w0 = width[:, :-1].unsqueeze(1).expand(-1, points.shape[1], -1).gather(2, best)
        w1 = width[:, 1:].unsqueeze(1).expand(-1, points.shape[1], -1).gather(2, best)
        half = (w0.squeeze(2) + tb * (w1.squeeze(2) - w0.squeeze(2))) / 2
    off = points - q
    dist = off.norm(dim=-1)
    limit = (half - _INSET_M).clamp_min(0.0)
    scale = torch.where(dist > half, limit / dist.clamp_min(1e-12), torch.ones_like(dist))
    return q + off * scale.unsqueeze(-1)


def _random_corridors(g, trial, dtype=torch.float32):
    n = int(torch.randint(1, 200, (1,), generator=g))
    c = int(torch.randint(1, 70, (1,), generator=g))
    k = int(torch.randint(1, 12, (1,), generator=g))
    if trial % 2:  # a wiggly random walk (many near-ties between segments)
        centre = torch.cumsum(torch.randn(n, c, 2, generator=g, dtype=dtype) * 2, 1)
    else:  # a smooth route, 2 m between points, heading drifting
        ang = torch.cumsum(torch.randn(n, c, generator=g, dtype=dtype) * 0.1, 1)
        step = torch.stack([ang.cos(), ang.sin()], -1) * 2.0
        centre = torch.cumsum(step, 1)
    centre = centre + torch.rand(n, 1, 2, generator=g, dtype=dtype) * 5000.0  # far from 0
    if trial % 3 == 0:  # a short route: the corridor repeats its end point
        centre[:, c // 2:] = centre[:, c // 2:c // 2 + 1]
    width = torch.rand(n, c, generator=g, dtype=dtype) * 4.0
    spread = (0.5, 2.0, 15.0)[trial % 3]
    pts = centre[:, :1] + torch.randn(n, k, 2, generator=g, dtype=dtype) * spread
    pts[:, :, 0] += torch.linspace(0, 20, k, dtype=dtype)
    return pts, centre, width


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_project_to_corridor_bit_equal_to_dense_reference(dtype):
    g = torch.Generator().manual_seed(14)
    for trial in range(120):
        pts, centre, width = _random_corridors(g, trial, dtype)
        if trial % 10 == 0:  # a non-finite point stays as the reference leaves it
            pts[0, 0, 0] = float("nan")
        want = _project_to_corridor_reference(pts, centre, width)
        got = project_to_corridor(pts, centre, width)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert torch.equal(got.nan_to_num(-7.0), want.nan_to_num(-7.0)), trial


def test_project_to_corridor_on_corridor_points_and_gradients():
    g = torch.Generator().manual_seed(3)
    pts, centre, width = _random_corridors(g, 1)
    # points exactly on centre-line vertices and exact ties between segments
    pts[:, 0] = centre[:, 0]
    pts[:, -1] = centre[:, -1]
    assert torch.equal(project_to_corridor(pts, centre, width),
                       _project_to_corridor_reference(pts, centre, width))
    # still differentiable in the points and the corridor (gradients to float rounding)
    p1, c1 = pts.clone().requires_grad_(True), centre.clone().requires_grad_(True)
    p2, c2 = pts.clone().requires_grad_(True), centre.clone().requires_grad_(True)
    project_to_corridor(p1, c1, width).square().sum().backward()
    _project_to_corridor_reference(p2, c2, width).square().sum().backward()
    # (coordinates ~5 km in float32: the squared loss's gradients are ~1e4)
    torch.testing.assert_close(p1.grad, p2.grad, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(c1.grad, c2.grad, rtol=1e-4, atol=1e-3)


def test_project_to_corridor_chunked_search_equal(monkeypatch):
    """The nearest-segment search runs in agent chunks over reused buffers: any chunking
    (here ~40 chunks, the last one short) gives the same result."""
    from lasil_pyg.sim import postprocess

    g = torch.Generator().manual_seed(5)
    pts, centre, width = _random_corridors(g, 2)
    want = _project_to_corridor_reference(pts, centre, width)
    n, k, c = pts.shape[0], pts.shape[1], centre.shape[1]
    monkeypatch.setattr(postprocess, "_CHUNK_ELEMENTS", max(1, (n // 40) * k * (c - 1)))
    assert torch.equal(project_to_corridor(pts, centre, width), want)
    with torch.inference_mode():  # the kept buffers work in and out of inference mode
        assert torch.equal(project_to_corridor(pts, centre, width), want)
    assert torch.equal(project_to_corridor(pts.double(), centre.double(), width.double()),
                       _project_to_corridor_reference(pts.double(), centre.double(),
                                                      width.double()))


# ------------------------------------------------------------------ neighbour graph
def test_neighbour_graph_equal_to_the_rule():
    """neighbour_graph against the brute-force rule (it replaced the KD-tree candidates +
    torch selection of before issue 14 as the reference when ties got their index order)."""
    from test_neighbour_kernel import brute_force

    from lasil_pyg.scene import graph

    if graph.torch_cluster is not None:
        pytest.skip("torch_cluster installed: the KD-tree path does not run")
    g = torch.Generator().manual_seed(1)
    for trial in range(60):
        n = int(torch.randint(0, 300, (1,), generator=g))
        if trial % 3 == 0:  # a coarse grid: exact ties and coincident vehicles
            origin = torch.randint(0, 8, (n, 2), generator=g).double() * 5.0
        else:
            origin = torch.rand(n, 2, generator=g, dtype=torch.float64) * 250.0
        batch = (torch.sort(torch.randint(0, 3, (n,), generator=g)).values
                 if trial % 4 == 0 else None)
        radius = float(torch.rand(1, generator=g)) * 30.0
        max_nb = int(torch.randint(0, 9, (1,), generator=g))
        loop = bool(trial % 2)
        want = torch.from_numpy(brute_force(origin.numpy(), None if batch is None
                                            else batch.numpy(), radius, max_nb, loop))
        got = graph.neighbour_graph(origin, radius, max_nb, loop, batch)
        assert got.dtype == torch.long and torch.equal(got, want), trial


# ------------------------------------------------------------------ frames
def _world_to_frame_reference(xy, origin, heading):
    xy, origin, heading = (torch.as_tensor(a) for a in (xy, origin, heading))
    o, h = (origin, heading) if xy.dim() == 2 else (origin.unsqueeze(-2), heading.unsqueeze(-2))
    d = xy - o
    c, s = h[..., 0], h[..., 1]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def _frame_to_world_reference(xy, origin, heading):
    xy, origin, heading = (torch.as_tensor(a) for a in (xy, origin, heading))
    o, h = (origin, heading) if xy.dim() == 2 else (origin.unsqueeze(-2), heading.unsqueeze(-2))
    c, s = h[..., 0], h[..., 1]
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]],
                       dim=-1) + o


@pytest.mark.parametrize("shape", [(40, 2), (40, 7, 2), (3, 40, 7, 2)])
@pytest.mark.parametrize("dtypes", [(torch.float32,) * 2, (torch.float64,) * 2,
                                    (torch.float32, torch.float64),
                                    (torch.float64, torch.float32)])
def test_frame_transforms_bit_equal(shape, dtypes):
    from lasil_pyg.scene.frames import frame_to_world, world_to_frame

    g = torch.Generator().manual_seed(2)
    xy = torch.rand(*shape, generator=g, dtype=dtypes[0]) * 4000.0
    origin = torch.rand(40, 2, generator=g, dtype=dtypes[1]) * 4000.0
    a = torch.rand(40, generator=g, dtype=dtypes[1]) * 6.3
    heading = torch.stack([a.cos(), a.sin()], -1)
    for fn, ref in ((world_to_frame, _world_to_frame_reference),
                    (frame_to_world, _frame_to_world_reference)):
        want = ref(xy, origin, heading)
        for got in (fn(xy, origin, heading), fn(xy.numpy(), origin.numpy(), heading.numpy())):
            assert got.dtype == want.dtype and torch.equal(got, want)
        with torch.inference_mode():
            assert torch.equal(fn(xy, origin, heading), want)
        # with autograd the plain expression runs (the in-place form has no backward)
        x = xy.clone().requires_grad_(True)
        out = fn(x, origin, heading)
        assert torch.equal(out.detach(), want)
        out.sum().backward()
        assert x.grad is not None


def _headings_reference(origin, dest, past, past_mask):
    d = dest - origin
    norm = d.norm(dim=-1, keepdim=True)
    to_dest = d / norm.clamp_min(1e-9)
    disp = past[:, -1:, :] - past[:, :-1, :]
    dn = disp.norm(dim=-1)
    ok = past_mask[:, :-1] & (dn >= 0.05)
    rank = torch.where(ok, torch.arange(ok.shape[1]), -1)
    best = rank.argmax(dim=1) if ok.shape[1] else torch.zeros(len(d), dtype=torch.long)
    has = ok.any(dim=1, keepdim=True)
    pick = disp[torch.arange(len(d)), best]
    pick = pick / pick.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    unit_x = torch.zeros_like(d)
    unit_x[:, 0] = 1.0
    return torch.where(norm > 1.0, to_dest, torch.where(has, pick, unit_x))


def test_headings_equal():
    from lasil_pyg.scene.frames import _headings

    g = torch.Generator().manual_seed(4)
    for p in (2, 3, 10):
        n = 300
        past = torch.cumsum(torch.randn(n, p, 2, generator=g, dtype=torch.float64) * 0.05, 1)
        mask = torch.rand(n, p, generator=g) > 0.3
        mask[:, -1] = True
        origin = past[:, -1]
        dest = origin + torch.randn(n, 2, generator=g, dtype=torch.float64) * 1.2
        assert torch.equal(_headings(origin, dest, past, mask),
                           _headings_reference(origin, dest, past, mask))


# ------------------------------------------------------------------ route progress
def test_route_advance_equal_to_argmin_form():
    import math

    from lasil_pyg.scene.gathers import RouteArrays

    g = torch.Generator().manual_seed(6)
    lengths = torch.randint(1, 80, (200,), generator=g)
    xy = torch.cumsum(torch.randn(int(lengths.sum()), 2, generator=g), 0)
    start = torch.cumsum(lengths, 0) - lengths
    routes = RouteArrays(xy, torch.ones(len(xy)), torch.zeros(len(xy), dtype=torch.long),
                         start, lengths)
    rows = torch.randint(0, 200, (500,), generator=g)
    prog = (torch.rand(500, generator=g) * lengths[rows]).long()
    pos = xy[start[rows] + prog] + torch.randn(500, 2, generator=g) * 3.0
    moved = torch.rand(500, generator=g) * 8.0
    pos[0] = float("nan")
    moved[1] = float("nan")
    got = routes.advance(rows, prog, pos, moved, 1.0, 20)
    # the rule written with argmin (before issue 14)
    k = torch.arange(0, 21)
    cand = torch.minimum(prog[:, None] + k[None, :], lengths[rows][:, None] - 1)
    pts = xy.index_select(0, (start[rows][:, None] + cand).flatten())
    d = (pts.view(*cand.shape, 2) - pos[:, None, :]).square().sum(-1)
    reach = torch.ceil(moved / 1.0) + 3.0
    d = torch.where(k[None, :].to(d.dtype) <= reach[:, None], d, torch.full_like(d, math.inf))
    want = cand.gather(1, d.argmin(dim=1, keepdim=True)).squeeze(1)
    assert torch.equal(got, want)
