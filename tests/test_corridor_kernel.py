"""The compiled route-corridor projection (``lasil_pyg/sim/_corridor_kernel.c``).

Its output must be bit-identical to the torch ops of ``project_to_corridor`` (the path that
runs on a GPU, with gradients, or with ``LASIL_PYG_PURE_PROJECTION=1``), and the function
must take the torch path wherever the kernel does not apply. Tests that need the compiled
module skip when it is not built; the fallback tests run either way.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_sim_speed_equivalence import _random_corridors

from lasil_pyg.sim import postprocess as pp
from lasil_pyg.sim.postprocess import corridor_kernel, project_to_corridor

K = pp._KERNEL
NOT_BUILT = ("lasil_pyg.sim._corridor_kernel is not built (no C compiler when the package was "
             "installed; `python setup.py build_ext --inplace` builds it)")
needs_kernel = pytest.mark.skipif(K is None, reason=NOT_BUILT)


@pytest.fixture(autouse=True)
def _kernel_by_default(monkeypatch):
    """The kernel's variant unless a test sets LASIL_PYG_PURE_PROJECTION itself (so the file
    also passes where the switch is set for the whole run)."""
    monkeypatch.delenv(pp.PURE_PROJECTION_ENV, raising=False)


def _assert_bits_equal(got, want):
    """Same shape, dtype, NaN positions and the same bits elsewhere (-0.0 != 0.0)."""
    assert got.shape == want.shape and got.dtype == want.dtype
    nan = want.isnan()
    assert torch.equal(got.isnan(), nan)
    assert torch.equal(got.nan_to_num(-7.0), want.nan_to_num(-7.0))
    ints = torch.int32 if want.dtype == torch.float32 else torch.int64
    assert torch.equal(got[~nan].view(ints), want[~nan].view(ints))


def _torch_path(pts, centre, width, monkeypatch):
    with monkeypatch.context() as m:
        m.setenv(pp.PURE_PROJECTION_ENV, "1")
        return project_to_corridor(pts, centre, width)


def _kernel_path(pts, centre, width):
    assert corridor_kernel(pts, centre, width) is not None
    return project_to_corridor(pts, centre, width)


def _cases(g, dtype, trials):
    """_random_corridors, plus the edge cases the kernel must treat like the torch ops."""
    for trial in range(trials):
        pts, centre, width = _random_corridors(g, trial, dtype)
        if centre.shape[1] < 2:
            centre, width = centre.repeat(1, 2, 1), width.repeat(1, 2)  # C = 2, one 0-length
        kind = trial % 8
        if kind == 1:  # points far off the corridor
            pts = pts + torch.randn(pts.shape, generator=g, dtype=dtype) * 1e4
        elif kind == 2:  # zero widths (the clamp's limit is 0)
            width = width * (torch.rand(width.shape, generator=g) < 0.5).to(dtype)
        elif kind == 3:  # non-finite points
            pts[0, 0, 0] = float("nan")
            pts[-1, -1, 1] = float("nan")
            pts[pts.shape[0] // 2, 0] = float("inf")
        elif kind == 4:  # points on vertices and exact ties on an integer grid
            centre = centre.round()
            pts = pts.round()
            pts[:, 0] = centre[:, 0]
        elif kind == 5:  # a NaN in a corridor
            centre[0, centre.shape[1] // 2, 1] = float("nan")
        yield trial, pts, centre, width


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_bit_equal_to_torch_path(dtype, monkeypatch):
    g = torch.Generator().manual_seed(21)
    for trial, pts, centre, width in _cases(g, dtype, 80):
        want = _torch_path(pts, centre, width, monkeypatch)
        got = _kernel_path(pts, centre, width)
        assert got.shape == want.shape, trial
        _assert_bits_equal(got, want)
        # the plain C search (other compilers, NaN batches) gives the same
        out = torch.empty_like(pts)
        K.project(pts.numpy(), centre.numpy(), width.numpy(), out.numpy(), pp._INSET_M,
                  corridor_kernel(pts, centre, width), True)
        _assert_bits_equal(out, want)


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,k,c", [(1, 1, 2), (1, 10, 56), (7, 1, 3), (3, 70, 5), (2, 5, 200)])
def test_kernel_shapes(n, k, c, dtype, monkeypatch):
    """N = 1, K = 1, K above the kernel's batch of points (64), long corridors."""
    g = torch.Generator().manual_seed(n * 1000 + k * 10 + c)
    centre = torch.cumsum(torch.randn(n, c, 2, generator=g, dtype=dtype), 1) + 300.0
    width = torch.rand(n, c, generator=g, dtype=dtype) * 4.0
    pts = centre[:, :1] + torch.randn(n, k, 2, generator=g, dtype=dtype) * 5.0
    _assert_bits_equal(_kernel_path(pts, centre, width),
                       _torch_path(pts, centre, width, monkeypatch))


_coord = st.integers(-40, 40).map(lambda v: v / 4.0)  # a coarse grid: ties and repeats


@needs_kernel
@settings(max_examples=150, deadline=None)
@given(st.integers(1, 4), st.integers(1, 6), st.integers(2, 9), st.data(),
       st.sampled_from([torch.float32, torch.float64]))
def test_kernel_bit_equal_property(n, k, c, data, dtype):
    def tensor(*shape, elements=_coord):
        values = data.draw(st.lists(elements, min_size=int(torch.Size(shape).numel()),
                                    max_size=int(torch.Size(shape).numel())))
        return torch.tensor(values, dtype=dtype).reshape(shape)

    pts, centre = tensor(n, k, 2), tensor(n, c, 2)
    width = tensor(n, c, elements=st.sampled_from([0.0, 0.5, 1.0, 3.0]))
    want = pp._project_torch(pts, centre, width)
    _assert_bits_equal(_kernel_path(pts, centre, width), want)


@needs_kernel
def test_kernel_used_when_built(monkeypatch):
    g = torch.Generator().manual_seed(4)
    pts, centre, width = _random_corridors(g, 1)
    want = pp._project_torch(pts, centre, width)

    def no_torch(*args):
        raise AssertionError("the torch path ran")

    monkeypatch.setattr(pp, "_project_torch", no_torch)
    _assert_bits_equal(project_to_corridor(pts, centre, width), want)
    with torch.inference_mode():  # inference tensors in, an inference tensor out
        out = project_to_corridor(pts, centre, width)
        assert out.is_inference()
    _assert_bits_equal(out, want)
    with torch.no_grad():  # inputs that require grad, but no graph is recorded
        p = pts.clone().requires_grad_(True)
        _assert_bits_equal(project_to_corridor(p, centre, width), want)
    # a non-contiguous plan (every other point) is copied, not misread
    # (each point's result depends on it and its corridor only)
    _assert_bits_equal(project_to_corridor(pts[:, ::2], centre, width), want[:, ::2])
    monkeypatch.setenv(pp.PURE_PROJECTION_ENV, "0")  # "0" does not turn it off
    _assert_bits_equal(project_to_corridor(pts, centre, width), want)


@needs_kernel
def test_norm_probe_matches_aten_dispatch(monkeypatch):
    """ATen's 2-vector norm is sqrt(fma(y, y, x*x)) in its AVX2/AVX512 kernels and
    sqrt(x*x + y*y) in the scalar one: the probe picks the matching variant, and its problem
    tells the two apart (exactly one of them reproduces the torch ops)."""
    capability = torch.backends.cpu.get_cpu_capability()
    for dtype in (torch.float32, torch.float64):
        with monkeypatch.context() as m:  # undone per dtype (the autouse fixture's stays)
            m.setattr(pp, "_NORM_FUSED", {})
            fused = pp._probe_norm(dtype)
            if capability in ("AVX2", "AVX512"):
                assert fused is True
            elif capability == "DEFAULT":
                assert fused is False
            assert fused is not None
            m.setattr(pp, "_probe_norm", lambda dtype, f=not fused: f)
            m.setattr(pp, "_NORM_FUSED", {})
            g = torch.Generator().manual_seed(0)  # 3000 points, most outside their corridor
            centre = torch.cumsum(torch.randn(300, 20, 2, generator=g, dtype=dtype), 1) + 900.0
            width = torch.rand(300, 20, generator=g, dtype=dtype) * 4.0
            pts = centre[:, :10] + torch.randn(300, 10, 2, generator=g, dtype=dtype) * 10.0
            assert not torch.equal(project_to_corridor(pts, centre, width),
                                   pp._project_torch(pts, centre, width))


@needs_kernel
def test_norm_probe_rejects_a_kernel_that_disagrees(monkeypatch):
    monkeypatch.setattr(pp, "_NORM_FUSED", {})
    real = pp._project_torch
    monkeypatch.setattr(pp, "_project_torch", lambda p, c, w: real(p, c, w) + 1e-3)
    assert pp._probe_norm(torch.float32) is None
    g = torch.Generator().manual_seed(0)
    pts, centre, width = _random_corridors(g, 1)
    assert corridor_kernel(pts, centre, width) is None  # cached: the torch path from then on


@needs_kernel
def test_scalar_aten_dispatch_in_a_subprocess():
    """With ATen's scalar kernels (ATEN_CPU_CAPABILITY=default) the probe picks the
    unfused norm, and the kernel still equals the torch ops."""
    code = (
        "import torch, sys; sys.path.insert(0, 'tests')\n"
        "from test_sim_speed_equivalence import _random_corridors\n"
        "from lasil_pyg.sim import postprocess as pp\n"
        "assert torch.backends.cpu.get_cpu_capability() == 'DEFAULT'\n"
        "g = torch.Generator().manual_seed(3)\n"
        "for dtype in (torch.float32, torch.float64):\n"
        "    for trial in range(20):\n"
        "        p, c, w = _random_corridors(g, trial, dtype)\n"
        "        if c.shape[1] < 2: continue\n"
        "        assert pp.corridor_kernel(p, c, w) is False\n"
        "        assert torch.equal(pp.project_to_corridor(p, c, w), pp._project_torch(p, c, w))\n"
    )
    env = dict(os.environ, ATEN_CPU_CAPABILITY="default")
    env.pop(pp.PURE_PROJECTION_ENV, None)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    subprocess.run([sys.executable, "-c", code], cwd=root, env=env, check=True, timeout=120)


@needs_kernel
def test_kernel_rejects_bad_buffers():
    p, c, w = torch.zeros(2, 3, 2), torch.zeros(2, 4, 2), torch.zeros(2, 4)
    out = torch.empty_like(p)
    with pytest.raises(ValueError, match="C >= 2"):
        K.project(p.numpy(), c[:, :1].contiguous().numpy(), w[:, :1].contiguous().numpy(),
                  out.numpy(), 1e-3, True)
    with pytest.raises(ValueError, match="one dtype"):
        K.project(p.numpy(), c.double().numpy(), w.numpy(), out.numpy(), 1e-3, True)
    with pytest.raises(ValueError, match="float32 or float64"):
        K.project(p.numpy(), c.numpy(), w.long().numpy(), out.numpy(), 1e-3, True)
    with pytest.raises(ValueError, match="contiguous"):
        K.project(p.numpy()[:, ::2], c.numpy(), w.numpy(), out.numpy(), 1e-3, True)


# ------------------------------------------------------------------ the torch path's cases


def test_torch_path_when_kernel_does_not_apply(monkeypatch):
    g = torch.Generator().manual_seed(6)
    pts, centre, width = _random_corridors(g, 1)
    assert centre.shape[1] >= 2
    # gradients needed: the differentiable torch ops
    p = pts.clone().requires_grad_(True)
    assert corridor_kernel(p, centre, width) is None
    out = project_to_corridor(p, centre, width)
    assert out.requires_grad
    out.sum().backward()
    assert p.grad is not None
    assert corridor_kernel(pts, centre.clone().requires_grad_(True), width) is None
    assert corridor_kernel(pts, centre, width.clone().requires_grad_(True)) is None
    # other dtypes, mixed dtypes, one-point corridors, other devices (meta: not the CPU)
    assert corridor_kernel(pts.half(), centre.half(), width.half()) is None
    assert corridor_kernel(pts.bfloat16(), centre.bfloat16(), width.bfloat16()) is None
    assert corridor_kernel(pts, centre.double(), width) is None
    assert corridor_kernel(pts, centre[:, :1], width[:, :1]) is None
    assert corridor_kernel(pts.to("meta"), centre.to("meta"), width.to("meta")) is None
    assert corridor_kernel(pts, centre.to("meta"), width) is None
    assert project_to_corridor(pts.to("meta"), centre.to("meta"), width.to("meta")).is_meta
    assert corridor_kernel(pts, centre, width[:, :-1]) is None  # shapes the kernel rejects
    # the environment switch, and a missing module
    monkeypatch.setenv(pp.PURE_PROJECTION_ENV, "1")
    assert corridor_kernel(pts, centre, width) is None
    monkeypatch.delenv(pp.PURE_PROJECTION_ENV)
    monkeypatch.setattr(pp, "_KERNEL", None)
    assert corridor_kernel(pts, centre, width) is None
    want = pp._project_torch(pts, centre, width)
    assert torch.equal(project_to_corridor(pts, centre, width), want)


def test_empty_and_one_point_corridors(monkeypatch):
    pts, centre, width = torch.zeros(0, 4, 2), torch.zeros(0, 5, 2), torch.zeros(0, 5)
    assert project_to_corridor(pts, centre, width) is pts
    g = torch.Generator().manual_seed(2)
    pts = torch.randn(3, 4, 2, generator=g) * 5
    centre, width = torch.zeros(3, 1, 2), torch.full((3, 1), 4.0)
    out = project_to_corridor(pts, centre, width)  # a disc of radius 2 (less the inset)
    assert (out.norm(dim=-1) <= 2.0).all()
    assert torch.equal(out, _torch_path(pts, centre, width, monkeypatch))
