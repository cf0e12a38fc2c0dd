"""The LASIL policy: per agent, a 2-D Gaussian over each of the next F positions."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from lasil_pyg.features import LAYOUT, POS_SCALE_M, FeatureLayout

from .egat import EGAT, scene_edge_inputs, scene_node_inputs

_STD_OFFSET = -3.0  # softplus(-3) * POS_SCALE_M ~ 1 m initial standard deviation


def constant_velocity(past: Tensor, past_mask: Tensor, n_future: int) -> Tensor:
    """[N, F, 2] constant-velocity extrapolation of the last observed step (0 velocity when
    only the current position is observed)."""
    v = (past[:, -1] - past[:, -2]) * past_mask[:, -2:].all(dim=1, keepdim=True).to(past.dtype)
    k = torch.arange(1, n_future + 1, device=past.device, dtype=past.dtype)
    return past[:, -1:, :] + k[None, :, None] * v[:, None, :]


class GaussianPolicy(torch.nn.Module):
    r"""EGAT network on :math:`(s_p, s_c)` -> for each future step :math:`t` a Gaussian
    :math:`\mathcal{N}(\mu_t, L_t L_t^\top)` over the agent-frame position, :math:`L_t`
    lower triangular with diagonal ``softplus(.) + min_std`` (the floor keeps the NLL finite).

    With ``cv_residual`` (default) the network predicts the mean as a correction of the
    constant-velocity extrapolation of the (possibly augmented) past: the same function
    class, but a far better starting point, which matters for NLL training (whose gradient
    on the mean shrinks as the predicted variance grows).

    Steps are independent given the scene (a diagonal-block covariance over the future);
    :meth:`sample` therefore draws each step's noise independently. Network outputs are in
    normalised units (``/ POS_SCALE_M``) and returned in metres.

    Args:
        hidden: EGAT width (paper: 512; 128 is CPU-sized).
        num_layers: graph convolutions. conv, conv_kwargs: see :class:`EGAT`.
        layout: feature layout (sizes of past, future, context, edges).
        min_std: floor (m) added to the diagonal of the Cholesky factor.
        cv_residual: predict the mean relative to constant-velocity extrapolation.
        mlp_layers, dropout, norm: see :class:`EGAT`.

    Shapes:
        forward(data) -> mean [N, F, 2] (m, agent frame), scale_tril [N, F, 2, 2] (m)
    """

    def __init__(self, hidden: int = 128, num_layers: int = 1, conv: str = "egat",
                 conv_kwargs: dict | None = None, layout: FeatureLayout = LAYOUT,
                 min_std: float = 0.1, mlp_layers: int = 2, dropout: float = 0.0,
                 norm: bool = False, cv_residual: bool = True):
        super().__init__()
        self.layout = layout
        self.min_std = float(min_std)
        self.cv_residual = bool(cv_residual)
        self.net = EGAT(layout.past_dim + layout.ctx_dim, hidden, layout.n_future * 5,
                        layout.edge_dim, num_layers=num_layers, conv=conv,
                        conv_kwargs=conv_kwargs, mlp_layers=mlp_layers, dropout=dropout,
                        norm=norm)

    def forward(self, data, past: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``past`` [N, P, 2] (m, agent frame) replaces ``data.past`` (e.g. VAE-augmented)."""
        return self.gaussian(self.network_outputs(data, past), data, past)

    def gaussian(self, out: Tensor, data, past: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(mean [N, F, 2], scale_tril [N, F, 2, 2])`` (m) from :meth:`network_outputs`."""
        mean = out[..., :2] * POS_SCALE_M
        if self.cv_residual:
            mean = mean + constant_velocity(data.past if past is None else past,
                                            data.past_mask, self.layout.n_future)
        d0, d1 = self.diagonals(out)
        # the factor [[d0, 0], [l10, d1]] in one stack (not three)
        tril = torch.stack([d0, torch.zeros_like(d0), out[..., 4], d1],
                           -1).view(*out.shape[:-1], 2, 2)
        return mean, tril * POS_SCALE_M

    def network_outputs(self, data, past: Tensor | None = None) -> Tensor:
        """[N, F, 5] the network's outputs per future step, normalised units: mean (x, y)
        (a correction of the constant-velocity extrapolation with ``cv_residual``), the
        factor's two diagonal entries before :meth:`diagonals`, its off-diagonal entry."""
        x = scene_node_inputs(data, past, self.layout)
        out = self.net(x, data.edge_index, scene_edge_inputs(data.edge_attr))
        return out.view(-1, self.layout.n_future, 5)

    def diagonals(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """The Cholesky factor's diagonal ``(d0, d1)`` [N, F] (normalised units) from
        :meth:`network_outputs`: ``softplus(. - 3) + min_std``."""
        floor = self.min_std / POS_SCALE_M
        # one softplus per diagonal entry: one over both would move the boundary between
        # the vectorised kernel and its scalar tail, whose exp rounds differently (the
        # training gradients changed in the last bit)
        d0 = F.softplus(out[..., 2] + _STD_OFFSET) + floor
        d1 = F.softplus(out[..., 3] + _STD_OFFSET) + floor
        return d0, d1

    @staticmethod
    def log_prob(mean: Tensor, scale_tril: Tensor, target: Tensor) -> Tensor:
        """[..., 2] Gaussian log density of ``target``, closed form for 2 x 2 factors."""
        d = target - mean
        l00, l10, l11 = scale_tril[..., 0, 0], scale_tril[..., 1, 0], scale_tril[..., 1, 1]
        y0 = d[..., 0] / l00
        y1 = (d[..., 1] - l10 * y0) / l11
        return -0.5 * (y0 * y0 + y1 * y1) - torch.log(l00) - torch.log(l11) - math.log(2 * math.pi)

    @staticmethod
    def nll(mean: Tensor, scale_tril: Tensor, target: Tensor, mask: Tensor) -> Tensor:
        """Mean negative log-likelihood over the valid (agent, step) pairs (0 if none).

        mean, target [N, F, 2]; scale_tril [N, F, 2, 2]; mask [N, F] bool.
        Equals ``-MultivariateNormal(mean, scale_tril=scale_tril).log_prob(target)``
        averaged over ``mask``.
        """
        m = mask.to(mean.dtype)
        # masked targets may hold anything: replace them by the mean (finite, no gradient)
        target = torch.where(mask.unsqueeze(-1), target, mean.detach())
        lp = GaussianPolicy.log_prob(mean, scale_tril, target)
        return -(lp * m).sum() / m.sum().clamp_min(1.0)

    @staticmethod
    def sample(mean: Tensor, scale_tril: Tensor, k: int,
               generator: torch.Generator | None = None) -> Tensor:
        """``k`` joint futures of all agents: [k, N, F, 2] = mean + L eps, eps ~ N(0, I).

        ``L eps`` in closed form for the 2 x 2 lower-triangular factor,
        ``(l00 e0, l10 e0 + l11 e1)``, instead of a batched matmul: the same random numbers
        (one ``randn`` of the same shape) and the same float operations as the matmul's
        kernel (products, then one addition without FMA), so the samples are bit-equal
        (``tests/test_policy_inference_speed.py``); only a ``-0.0`` product could come out
        as ``+0.0`` there, which no sum sees."""
        eps = torch.randn((k, *mean.shape), generator=generator, device=mean.device,
                          dtype=mean.dtype)
        return GaussianPolicy.add_noise(mean, scale_tril, eps)

    @staticmethod
    def add_noise(mean: Tensor, scale_tril: Tensor, eps: Tensor) -> Tensor:
        """``mean + L eps`` for standard-normal ``eps`` [..., N, F, 2] (:meth:`sample`'s
        closed form)."""
        # (l00 e0, l11 e1) in one product with the diagonal [N, F, 2], then + l10 e0
        le = eps * scale_tril.diagonal(dim1=-2, dim2=-1)
        le[..., 1] += scale_tril[..., 1, 0] * eps[..., 0]
        return mean + le

    def world_plan(self, data, noise: Tensor | None = None) -> Tensor:
        """[N, F, 2] world positions of one plan per agent: ``mean + L noise`` (``noise``
        [N, F, 2] standard normal, as :meth:`sample` draws it; None: the mean), taken from
        each agent's frame to the world (``data.origin`` / ``data.heading``).

        Without gradients, on the CPU, in float32 (the simulator's case): the network, the
        factor's diagonals, then one compiled pass for the mean, the noise and the frame
        (``lasil_pyg.scene._frame_kernel.plan_world``; ~50 small torch ops fewer, the same
        values bit for bit, tests/test_policy_inference_speed.py); otherwise the torch ops.
        """
        from lasil_pyg.scene import frame_to_world

        if not self.world_plan_applies():  # a subclass's own forward / sampler
            mean, scale_tril = self(data)
        else:
            out = self.network_outputs(data)
            kernel = self._world_plan_kernel(out, data, noise)
            if kernel is not None:
                d0, d1 = self.diagonals(out)
                world = torch.empty(out.shape[0], out.shape[1], 2, dtype=out.dtype)
                kernel.plan_world(out.numpy(), d0.numpy(), d1.numpy(),
                                  data.past.contiguous().numpy(),
                                  data.past_mask.contiguous().numpy(),
                                  None if noise is None else noise.contiguous().numpy(),
                                  data.origin.contiguous().numpy(),
                                  data.heading.contiguous().numpy(), POS_SCALE_M,
                                  self.cv_residual, world.numpy())
                return world
            mean, scale_tril = self.gaussian(out, data)
        xy = mean if noise is None else self.add_noise(mean, scale_tril, noise)
        return frame_to_world(xy, data.origin, data.heading)

    def world_plan_applies(self) -> bool:
        """Whether :meth:`world_plan` is this network's plan: False for a subclass with its
        own ``forward`` or ``sample`` (the simulator then plans through those)."""
        cls = type(self)
        return cls.forward is GaussianPolicy.forward and cls.sample is GaussianPolicy.sample

    @staticmethod
    def _world_plan_kernel(out: Tensor, data, noise: Tensor | None):
        """The compiled module where :meth:`world_plan` may take its compiled pass on the
        network's outputs ``out`` (built and not switched off by ``LASIL_PYG_PURE_SCENE``,
        no gradient recorded, every input a float32 CPU tensor, ``out`` contiguous), else
        None."""
        from lasil_pyg.scene.kernel import scene_kernel

        kernel = scene_kernel()
        if kernel is None or torch.is_grad_enabled():
            return None
        ts = [out, data.past, data.origin, data.heading, *([] if noise is None else [noise])]
        ok = (all(t.device.type == "cpu" and t.dtype == torch.float32 for t in ts)
              and out.is_contiguous() and data.past_mask.dtype == torch.bool)
        return kernel if ok else None
