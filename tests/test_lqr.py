"""LQR smoother against a generic solver on random inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from lasil_pyg.sim.lqr import LQRSmoother


def _rollout(p0, v0, acc, dt, disc):
    """Forward-simulate the double integrator step by step (independent of the matrices)."""
    c = dt * dt if disc == "paper" else 0.5 * dt * dt
    p, v, out = p0.copy(), v0.copy(), []
    for a in acc:
        p = p + dt * v + c * a
        v = v + dt * a
        out.append(p)
    return np.stack(out)


def _generic(p0, v0, targets, dt, eta, disc):
    n = len(targets)

    def residual(x):
        acc = x.reshape(n, 2)
        pos = _rollout(p0, v0, acc, dt, disc)
        return np.concatenate([(pos - targets).ravel(), np.sqrt(eta) * acc.ravel()])

    sol = least_squares(residual, np.zeros(2 * n), xtol=1e-14, ftol=1e-14, gtol=1e-14)
    return _rollout(p0, v0, sol.x.reshape(n, 2), dt, disc)


@pytest.mark.parametrize("disc", ["paper", "exact"])
@pytest.mark.parametrize("eta", [1.0, 0.1, 5.0])
def test_lqr_matches_generic_solver(disc, eta):
    rng = np.random.default_rng(0)
    n, dt, batch = 10, 0.4, 6
    p0 = rng.normal(0, 20, (batch, 2))
    v0 = rng.normal(0, 8, (batch, 2))
    targets = p0[:, None] + rng.normal(0, 15, (batch, n, 2)).cumsum(1)
    lqr = LQRSmoother(n_steps=n, dt=dt, eta=eta, discretisation=disc)
    plan = lqr(torch.from_numpy(p0), torch.from_numpy(v0), torch.from_numpy(targets)).numpy()
    for i in range(batch):
        ref = _generic(p0[i], v0[i], targets[i], dt, eta, disc)
        np.testing.assert_allclose(plan[i], ref, atol=1e-6, rtol=1e-6)


def test_lqr_zero_eta_tracks_targets_and_float32():
    rng = np.random.default_rng(1)
    p0 = torch.tensor(rng.normal(0, 5, (4, 2)), dtype=torch.float32)
    v0 = torch.tensor(rng.normal(0, 5, (4, 2)), dtype=torch.float32)
    tg = torch.tensor(rng.normal(0, 5, (4, 10, 2)), dtype=torch.float32)
    plan = LQRSmoother(eta=0.0)(p0, v0, tg)
    assert plan.dtype == torch.float32
    torch.testing.assert_close(plan, tg, atol=1e-3, rtol=1e-3)


def test_lqr_keeps_constant_velocity_motion():
    # Targets on the constant-velocity line are reachable with zero acceleration: no change.
    p0 = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    v0 = torch.tensor([[3.0, -1.0]], dtype=torch.float64)
    t = torch.arange(1, 11, dtype=torch.float64)[:, None] * 0.4
    tg = (p0 + t * v0).unsqueeze(0)
    for disc in ("paper", "exact"):
        torch.testing.assert_close(LQRSmoother(discretisation=disc)(p0, v0, tg), tg)


def test_lqr_rejects_bad_input():
    with pytest.raises(ValueError, match="discretisation"):
        LQRSmoother(discretisation="euler")
    with pytest.raises(ValueError, match="steps"):
        LQRSmoother(n_steps=10)(torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(1, 5, 2))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("lead", [(0,), (1,), (257,), (3, 5)])
def test_lqr_one_matrix_product_equals_per_vehicle_form(dtype, lead):
    # the smoother applies W as one [n, n+2] x [n+2, N*2] product; the per-vehicle broadcast
    # form (W @ [p0, v0, targets] for each vehicle) it replaced may differ in summation order only
    g = torch.Generator().manual_seed(len(lead) + lead[0])
    p0 = torch.randn(*lead, 2, generator=g, dtype=dtype) * 1000.0
    v0 = torch.randn(*lead, 2, generator=g, dtype=dtype) * 5.0
    tg = p0.unsqueeze(-2) + torch.randn(*lead, 10, 2, generator=g, dtype=dtype) * 10.0
    lqr = LQRSmoother()
    got = lqr(p0, v0, tg)
    x = torch.cat([p0.unsqueeze(-2), v0.unsqueeze(-2), tg], dim=-2)
    ref = torch.matmul(lqr.matrix.to(dtype), x)
    assert got.shape == ref.shape == tg.shape and got.dtype == dtype
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got, ref, rtol=tol, atol=tol * 4096)


def test_lqr_is_differentiable():
    p0 = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    v0 = torch.randn(4, 2, dtype=torch.float64)
    tg = torch.randn(4, 10, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: LQRSmoother()(a, v0, b), (p0, tg))
