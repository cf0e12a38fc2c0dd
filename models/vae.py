r"""VAEs of the past trajectory: the context-conditioned one of LASIL and a naive ablation.

Both are trained (by ``LASILModule``) to model the *learner's* past trajectories; encoding an
expert state and decoding it again yields a learner-aware reconstruction
(:meth:`augment`), on which the policy is then supervised.

Losses are in normalised units (positions / ``POS_SCALE_M``): ``recon_nll`` is the
Gaussian negative log-likelihood summed over an agent's valid past entries (x and y of every
observed step) and averaged over agents, ``kl`` is :math:`KL(q(z|\cdot) \Vert N(0, I))`
summed over the latent dimensions and averaged over agents, so ``recon_nll + kl`` is the
negative ELBO per agent.

Choices (the paper's ``L_VAE = -E_q[log p(s_p | z, s_c)] + KL(q(z | s_p, s_c) || N(0, I))``):

- the reconstruction term is *summed* over the 2P past coordinates, as the ELBO of a
  factorised Gaussian is; a mean over them would weigh the KL ~2P = 20 times more;
- the decoder receives the past mask (which steps exist) with z and s_c: it is known for
  expert and learner states alike and is not a target;
- :meth:`augment` *samples* the decoder (``z ~ q``, then ``s_p' ~ p(s_p | z, s_c)``);
- inputs are the same origin-perturbed frames the policy sees (``LASILModule`` reframes
  expert scenes; simulator scenes carry the noise already), so the current position is not
  the constant (0, 0) whose log-std would collapse to its clamp.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from lasil_pyg.features import LAYOUT, POS_SCALE_M, FeatureLayout, normalise_ctx

from .egat import EGAT, scene_edge_inputs, scene_node_inputs

_LOG_STD_MIN, _LOG_STD_MAX = -6.0, 3.0  # normalised units: 5 cm .. 400 m at POS_SCALE 20 m
_LOGVAR_MIN, _LOGVAR_MAX = -12.0, 8.0
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_PER_AGENT = ("past_mean", "past_log_std")  # loss_terms entries that are not losses


def gaussian_nll(x: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """Element-wise -log N(x; mean, exp(log_std)^2)."""
    return 0.5 * ((x - mean) * torch.exp(-log_std)) ** 2 + log_std + _HALF_LOG_2PI


def kl_std_normal(mu: Tensor, logvar: Tensor) -> Tensor:
    """[N] KL(N(mu, exp(logvar)) || N(0, I)) summed over the last dim."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(dim=-1)


class _PastVAE(torch.nn.Module):
    """Shared pieces: encoder, reparameterisation, KL, masked past reconstruction, augment."""

    def __init__(self, hidden: int = 128, latent_dim: int = 8, num_layers: int = 1,
                 conv: str = "egat", conv_kwargs: dict | None = None,
                 layout: FeatureLayout = LAYOUT, mlp_layers: int = 2, dropout: float = 0.0,
                 norm: bool = False):
        super().__init__()
        self.layout, self.latent_dim = layout, latent_dim
        kw = dict(num_layers=num_layers, conv=conv, conv_kwargs=conv_kwargs,
                  mlp_layers=mlp_layers, dropout=dropout, norm=norm)
        self.encoder = EGAT(layout.past_dim + layout.ctx_dim, hidden, 2 * latent_dim,
                            layout.edge_dim, **kw)
        dec_in, dec_out = self._decoder_dims(layout, latent_dim)
        self.decoder = EGAT(dec_in, hidden, dec_out, layout.edge_dim, **kw)

    @staticmethod
    def _decoder_dims(layout: FeatureLayout, latent_dim: int) -> tuple[int, int]:
        """(input width, output width) of the decoder EGAT."""
        raise NotImplementedError

    def loss_terms(self, data, past: Tensor | None = None, past_mask: Tensor | None = None,
                   generator: torch.Generator | None = None) -> dict[str, Tensor]:
        raise NotImplementedError

    def loss(self, data, past: Tensor | None = None, past_mask: Tensor | None = None,
             generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """``dict(recon_nll, kl, ...)`` scalars averaged over agents (units: module docstring)."""
        return _mean_terms(self.loss_terms(data, past, past_mask, generator))

    def encode(self, data, past: Tensor | None = None,
               past_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """q(z | s_p, s_c): ``(mu, logvar)`` [N, latent_dim]; ``past`` replaces ``data.past``."""
        x = scene_node_inputs(data, past, self.layout, past_mask)
        out = self.encoder(x, data.edge_index, scene_edge_inputs(data.edge_attr))
        mu, logvar = out.chunk(2, dim=-1)
        return mu, logvar.clamp(_LOGVAR_MIN, _LOGVAR_MAX)

    @staticmethod
    def reparameterise(mu: Tensor, logvar: Tensor,
                       generator: torch.Generator | None = None) -> Tensor:
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + torch.exp(0.5 * logvar) * eps

    def _decode_raw(self, z: Tensor, data, past_mask: Tensor) -> Tensor:
        raise NotImplementedError

    def decode(self, z: Tensor, data, past_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """p(s_p | ...): ``(mean [N, P, 2] m in the agent frame, log_std [N, P, 2] of metres)``.

        ``past_mask`` [N, P] (default ``data.past_mask``) tells the decoder which past steps
        exist (a vehicle that entered 1.2 s ago has 3): it is an input, not a target."""
        out = self._decode_raw(z, data, data.past_mask if past_mask is None else past_mask)
        P = self.layout.n_past
        # one split (one gradient write in backward), not a slice per block
        mean, log_std, _ = out.split([2 * P, 2 * P, out.shape[1] - 4 * P], dim=1)
        mean = mean.view(-1, P, 2)
        log_std = log_std.view(-1, P, 2).clamp(_LOG_STD_MIN, _LOG_STD_MAX)
        return mean * POS_SCALE_M, log_std + math.log(POS_SCALE_M)

    def _past_nll(self, mean_m: Tensor, log_std_m: Tensor, past: Tensor,
                  mask: Tensor) -> Tensor:
        """[N] NLL (normalised units) summed over each agent's valid past entries."""
        nll = gaussian_nll(past / POS_SCALE_M, mean_m / POS_SCALE_M,
                           log_std_m - math.log(POS_SCALE_M))
        return (nll.sum(-1) * mask.to(nll.dtype)).sum(-1)

    @staticmethod
    def sample_past(mean: Tensor, log_std: Tensor,
                    generator: torch.Generator | None = None) -> Tensor:
        """A sample of the decoder's Gaussian ``mean + exp(log_std) * eps`` ([N, P, 2] m)."""
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + log_std.exp() * eps

    @torch.no_grad()
    def augment(self, data, generator: torch.Generator | None = None,
                sample_decoder: bool = True) -> Tensor:
        """A learner-aware reconstruction of ``data.past``: [N, P, 2] m, detached.

        Samples ``z ~ q(z | s_p, s_c)`` and then ``s_p' ~ p(s_p | z, s_c)`` (the paper
        samples the reconstruction; ``sample_decoder=False`` returns the decoder mean);
        zero where ``data.past_mask`` is False.
        """
        mu, logvar = self.encode(data)
        z = self.reparameterise(mu, logvar, generator)
        mean, log_std = self.decode(z, data)
        if sample_decoder:
            mean = self.sample_past(mean, log_std, generator)
        return (mean * data.past_mask.unsqueeze(-1).to(mean.dtype)).detach()


class ContextConditionedVAE(_PastVAE):
    r"""Encoder :math:`q(z \mid s_p, s_c)` and decoder :math:`p(s_p \mid z, s_c)`, both
    :class:`EGAT` networks, diagonal Gaussians, prior :math:`N(0, I)`.

    Args:
        hidden: EGAT width (paper: 512). latent_dim: size of z (paper: 8).
        num_layers: graph convolutions in encoder and decoder (paper: 1).
        conv, conv_kwargs: graph convolution (see :class:`EGAT`).
        layout: feature layout.

    Shapes:
        encode(data) -> mu, logvar [N, latent_dim]; decode(z [N, latent_dim], data) ->
        mean, log_std [N, P, 2]; augment(data) -> [N, P, 2]
    """

    @staticmethod
    def _decoder_dims(layout: FeatureLayout, latent_dim: int) -> tuple[int, int]:
        # decoder sees (z, s_c, past mask); outputs mean and log-std of the past
        return latent_dim + layout.ctx_dim + layout.n_past, 4 * layout.n_past

    def _decode_raw(self, z: Tensor, data, past_mask: Tensor) -> Tensor:
        x = torch.cat([z, normalise_ctx(data.ctx, self.layout), past_mask.to(z.dtype)], dim=1)
        return self.decoder(x, data.edge_index, scene_edge_inputs(data.edge_attr))

    def loss_terms(self, data, past: Tensor | None = None, past_mask: Tensor | None = None,
                   generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Per-agent terms of :meth:`loss`: ``recon_nll`` [N], ``kl`` [N], and ``past_mean``
        [N, P, 2] (m): the decoder mean for this forward's ``z ~ q(z | s_p, s_c)``, i.e. an
        :meth:`augment` sample (unmasked, not detached), so one forward serves both."""
        past = data.past if past is None else past
        past_mask = data.past_mask if past_mask is None else past_mask
        mu, logvar = self.encode(data, past, past_mask)
        z = self.reparameterise(mu, logvar, generator)
        mean, log_std = self.decode(z, data, past_mask)
        return {"recon_nll": self._past_nll(mean, log_std, past, past_mask),
                "kl": kl_std_normal(mu, logvar), "past_mean": mean, "past_log_std": log_std}



class NaiveVAE(_PastVAE):
    r"""Ablation 'w/o context-conditioned': encoder :math:`q(z \mid s_p, s_c)`, decoder
    :math:`p(s_p, s_c \mid z)` (sees only z and the graph) reconstructing the normalised past
    and the normalised context. Same interface as :class:`ContextConditionedVAE`;
    ``loss`` additionally returns ``recon_past`` and ``recon_ctx`` (``recon_nll`` = their sum).
    """

    @staticmethod
    def _decoder_dims(layout: FeatureLayout, latent_dim: int) -> tuple[int, int]:
        # decoder sees z and the past mask; outputs mean and log-std of the past and of the
        # context
        return latent_dim + layout.n_past, 4 * layout.n_past + 2 * layout.ctx_dim

    def _decode_raw(self, z: Tensor, data, past_mask: Tensor) -> Tensor:
        x = torch.cat([z, past_mask.to(z.dtype)], dim=1)
        return self.decoder(x, data.edge_index, scene_edge_inputs(data.edge_attr))

    def decode_ctx(self, z: Tensor, data) -> tuple[Tensor, Tensor]:
        """Normalised-context reconstruction ``(mean, log_std)`` [N, C]."""
        out = self._decode_raw(z, data, data.past_mask)[:, 4 * self.layout.n_past:]
        mean, log_std = out.chunk(2, dim=-1)
        return mean, log_std.clamp(_LOG_STD_MIN, _LOG_STD_MAX)

    def loss_terms(self, data, past: Tensor | None = None, past_mask: Tensor | None = None,
                   generator: torch.Generator | None = None) -> dict[str, Tensor]:
        """Per-agent terms of :meth:`loss` ([N] each) and ``past_mean`` [N, P, 2] (see
        :meth:`ContextConditionedVAE.loss_terms`)."""
        past = data.past if past is None else past
        past_mask = data.past_mask if past_mask is None else past_mask
        mu, logvar = self.encode(data, past, past_mask)
        z = self.reparameterise(mu, logvar, generator)
        out = self._decode_raw(z, data, past_mask)
        P = self.layout.n_past
        mean = out[:, : 2 * P].view(-1, P, 2)
        log_std = out[:, 2 * P: 4 * P].view(-1, P, 2).clamp(_LOG_STD_MIN, _LOG_STD_MAX)
        c_mean, c_log_std = out[:, 4 * P:].chunk(2, dim=-1)
        c_log_std = c_log_std.clamp(_LOG_STD_MIN, _LOG_STD_MAX)
        mean_m = mean * POS_SCALE_M
        rp = self._past_nll(mean_m, log_std + math.log(POS_SCALE_M), past, past_mask)
        rc = gaussian_nll(normalise_ctx(data.ctx, self.layout), c_mean, c_log_std).sum(-1)
        return {"recon_nll": rp + rc, "recon_past": rp, "recon_ctx": rc,
                "kl": kl_std_normal(mu, logvar), "past_mean": mean_m,
                "past_log_std": log_std + math.log(POS_SCALE_M)}



def _mean_terms(terms: dict[str, Tensor]) -> dict[str, Tensor]:
    """Per-agent terms -> scalars averaged over agents (0 without agents); drops the
    per-agent reconstructions ``past_mean`` / ``past_log_std``."""
    n = max(terms["kl"].shape[0], 1)
    return {k: v.sum() / n for k, v in terms.items() if k not in _PER_AGENT}
