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
