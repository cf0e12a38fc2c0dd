"""Finite-horizon LQR smoothing of planned trajectories as one precomputed linear map.

Per axis the vehicle is a double integrator with state ``(p, v)`` and control ``a``:

* ``'paper'`` (default): ``p_{t+1} = p_t + dt v_t + dt^2 a_t``, ``v_{t+1} = v_t + dt a_t``
  (the form written in the LASIL paper);
* ``'exact'``: ``p_{t+1} = p_t + dt v_t + dt^2/2 a_t`` (zero-order-hold discretisation).

The default is ``'paper'``: it is the form the paper's ``eta_a = 1`` was chosen with, and in
it the velocity state is exactly the backward difference of positions,
``v_{t+1} = (p_{t+1} - p_t) / dt``, which is how the simulator estimates the current velocity
``v_0`` from the 0.4 s history; with ``'exact'`` that difference is the mid-step velocity.

The cost over the ``n`` planned steps ``t = 1..n`` (controls ``a_0..a_{n-1}``) is::

    J = sum_t ||p_t - target_t||^2 + eta * sum_t ||a_t||^2

Stacking the horizon, ``P = Phi x_0 + G a`` with ``Phi [n, 2]`` and lower-triangular
``G [n, n]``; the minimiser is ``a* = (G^T G + eta I)^{-1} G^T (T - Phi x_0)``, so the
optimal positions ``P* = W [p_0, v_0, target_1..target_n]^T`` for one fixed
``W [n, n + 2]``, identical for both axes and every vehicle. Applying it is one matrix
product over all vehicles and both axes.
"""

from __future__ import annotations

import numpy as np
import torch

DISCRETISATIONS = ("paper", "exact")


def horizon_matrices(n_steps: int, dt: float, discretisation: str) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """Stacked dynamics of one axis: positions ``p_1..p_n = Phi @ (p0, v0) + G @ a``.

    Returns ``Phi [n, 2]`` and ``G [n, n]`` (float64).
    """
    if discretisation not in DISCRETISATIONS:
        raise ValueError(f"LQR discretisation must be one of {DISCRETISATIONS}, "
                         f"got {discretisation!r}")
    c = dt * dt if discretisation == "paper" else 0.5 * dt * dt
    t = np.arange(1, n_steps + 1, dtype=np.float64)
    phi = np.stack([np.ones(n_steps), t * dt], axis=1)
    # p_t = p_0 + t dt v_0 + sum_{k<t} (c + (t - 1 - k) dt^2) a_k
    k = np.arange(n_steps, dtype=np.float64)
    lag = t[:, None] - 1.0 - k[None, :]
    g = np.where(lag >= 0, c + lag * dt * dt, 0.0)
    return phi, g


def lqr_matrix(n_steps: int = 10, dt: float = 0.4, eta: float = 1.0,
               discretisation: str = "paper") -> np.ndarray:
    """``W [n, n + 2]`` (float64) mapping ``(p0, v0, targets)`` to the LQR-optimal positions."""
    if eta < 0:
        raise ValueError(f"LQR eta must be >= 0, got {eta}")
    phi, g = horizon_matrices(n_steps, dt, discretisation)
    # K = (G^T G + eta I)^{-1} G^T; solve rather than invert for conditioning.
    k = np.linalg.solve(g.T @ g + eta * np.eye(n_steps), g.T)
    gk = g @ k
    w_x = (np.eye(n_steps) - gk) @ phi  # [n, 2] on (p0, v0)
    return np.concatenate([w_x, gk], axis=1)


class LQRSmoother:
    """Smooth planned positions with the precomputed LQR map (see module docstring).

    Args:
        n_steps: planning horizon ``n`` (the policy's future length).
        dt: step length in s.
        eta: control cost weight ``eta_a``.
        discretisation: ``'paper'`` (default) or ``'exact'``.
    """

    def __init__(self, n_steps: int = 10, dt: float = 0.4, eta: float = 1.0,
                 discretisation: str = "paper"):
        self.n_steps = int(n_steps)
        self.dt = float(dt)
        self.eta = float(eta)
        self.discretisation = discretisation
        self.matrix = torch.from_numpy(lqr_matrix(self.n_steps, self.dt, self.eta,
                                                  discretisation))  # [n, n + 2] float64
        self._cache: dict[tuple[torch.device, torch.dtype], torch.Tensor] = {}

    def _w(self, like: torch.Tensor) -> torch.Tensor:
        key = (like.device, like.dtype)
        if key not in self._cache:
            # a normal tensor even when first needed under inference_mode (a later smoothing
            # with gradients may save it for backward)
            with torch.inference_mode(False):
                self._cache[key] = self.matrix.to(device=like.device, dtype=like.dtype)
        return self._cache[key]

    def __call__(self, p0: torch.Tensor, v0: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """``p0 [N, 2]``, ``v0 [N, 2]``, ``targets [N, n, 2]`` -> plan ``[N, n, 2]``."""
        if targets.shape[-2] != self.n_steps:
            raise ValueError(f"LQRSmoother: targets have {targets.shape[-2]} steps, "
                             f"expected {self.n_steps}")
        x = torch.cat([p0.unsqueeze(-2), v0.unsqueeze(-2), targets], dim=-2)  # [N, n+2, 2]
        lead, m = x.shape[:-2], x.shape[-2]
        # one [n, n+2] x [n+2, N*2] matrix product instead of N broadcast [n, n+2] x [n+2, 2]
        # ones (a batched matmul of tiny matrices costs ~4x more on a CPU); rounding may
        # differ from that form in the last bits (summation order)
        cols = x.reshape(-1, m, 2).transpose(0, 1).reshape(m, -1)  # [n+2, N*2]
        return self.from_columns(cols).reshape(*lead, self.n_steps, 2)

    def from_columns(self, cols: torch.Tensor) -> torch.Tensor:
        """The plan ``[N, n, 2]`` from the stacked inputs ``cols [n + 2, 2 N]`` (column
        ``2 i + c``: axis ``c`` of vehicle ``i``'s ``p0, v0, target_1 .. target_n``)."""
        y = torch.mm(self._w(cols), cols)  # [n, N*2]
        return y.view(self.n_steps, -1, 2).transpose(0, 1).reshape(-1, self.n_steps, 2)

    def __repr__(self) -> str:
        return (f"LQRSmoother(n_steps={self.n_steps}, dt={self.dt}, eta={self.eta}, "
                f"discretisation={self.discretisation!r})")
