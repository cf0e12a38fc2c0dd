"""``LASILModule``: co-training of the scene VAE and the Gaussian policy (LASIL).

Per training step (``B`` expert scenes, ``N`` agents; ``sigma`` = ``origin_noise_std``):

1. **Frames.** Every expert agent's frame origin is perturbed (``sigma``, 2 m in the paper)
   (:func:`lasil_pyg.scene.reframe`); learner scenes come from the simulator, which applies
   the same noise (:attr:`LASILModule.scene_cfg`). The VAE and the policy see these frames.
2. **VAE.** ``L_VAE = L(expert s_p | s_c) + lambda * L(learner s_p | s_c)``, each term the
   reconstruction NLL + KL (:mod:`lasil_pyg.models.vae`), the learner scenes drawn from
   :attr:`LASILModule.learner_buffer` (filled by
   :class:`lasil_pyg.callbacks.LearnerRolloutCallback`). Expert and learner go through one
   forward as one disjoint graph.
3. **Augmentation.** For the expert agents of that same forward, ``z ~ q(z | s_p, s_c)`` and
   ``s_p' ~ p(s_p | z, s_c)`` (a decoder sample, detached, ``augment_sample``).
4. **Policy.** The frame is re-centred on the *augmented* current position ``s_p'[-1]`` with
   fresh noise (the vehicle is displaced, not only its history), and the policy's loss is
   the Gaussian NLL of the expert's recorded future from there.

Variants (:data:`VARIANTS`, a registry of :class:`Variant` objects; ``model.variant`` is the
key, so adding a variant means registering one object with :func:`register_variant`):

============ ================================ =====================================
variant      VAE                              policy input
============ ================================ =====================================
``lasil``    ``ContextConditionedVAE``        augmented state, re-perturbed origin
``naive_vae`` ``NaiveVAE`` (no conditioning)  same
``bc``       none                             expert state, re-perturbed origin
============ ================================ =====================================

The paper's rows map onto these: *LASIL* = ``lasil``; *w/o Context-conditioned* =
``naive_vae``; *w/o Augmentation* = ``bc`` evaluated with projection and LQR; *BC* = the same
``bc`` training evaluated without projection and LQR (``project=False, lqr=False``);
*w/o On-road Projection* / *w/o LQR* = ``lasil`` evaluated with that switch off
(:attr:`sim_cfg`, also used by the learner rollouts during training).

Optimisation: one Adam over both parameter sets. The policy only sees the *detached*
augmented state, so the policy and VAE losses share no parameters, and with gradient
clipping applied **per network** (:meth:`configure_gradient_clipping`: the trainer's
``gradient_clip_val`` bounds the policy's and the VAE's gradient norm separately, the clip
factor of each is logged) one Adam over the union is exactly two Adams with the same
learning rate (Adam's update is per parameter).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import lightning.pytorch as pl
import torch
from torch_geometric.data import Batch

from lasil_pyg.features import STEP_DT, FeatureLayout
from lasil_pyg.models.policy import GaussianPolicy
from lasil_pyg.models.vae import ContextConditionedVAE, NaiveVAE
from lasil_pyg.replay import LearnerReplayBuffer

# Hyper-parameters that fix the network shapes: a checkpoint must agree on them.
MODEL_FORMAT = 2
"""Version of the networks' input/output definitions (2: the VAE decoder reads the past mask)."""
_SHAPE_KEYS = ("variant", "hidden", "latent_dim", "num_layers", "conv", "n_past", "n_future",
               "n_waypoints", "edge_heading")


@dataclass(frozen=True)
class Variant:
    """One training variant of :class:`LASILModule`.

    Args:
        vae: the scene VAE's class (called as ``vae(hidden, latent_dim=, num_layers=, conv=,
            conv_kwargs=, layout=)``); ``None``: no VAE (behaviour cloning: no augmentation,
            no learner term, no learner rollouts needed).
        label: a human-readable name (figures, tables).
    """

    vae: Callable[..., torch.nn.Module] | None = None
    label: str = ""

    def build_vae(self, hidden: int, latent_dim: int, num_layers: int, conv: str,
                  conv_kwargs: dict[str, Any] | None, layout: FeatureLayout
                  ) -> torch.nn.Module | None:
        if self.vae is None:
            return None
        return self.vae(hidden, latent_dim=latent_dim, num_layers=num_layers, conv=conv,
                        conv_kwargs=conv_kwargs, layout=layout)


VARIANTS: dict[str, Variant] = {
    "lasil": Variant(ContextConditionedVAE, label="LASIL"),
    "bc": Variant(None, label="BC"),
    "naive_vae": Variant(NaiveVAE, label="w/o Context-conditioned"),
}
"""``model.variant`` -> :class:`Variant` (see the module docstring)."""


def register_variant(name: str, variant: Variant) -> None:
    """Add a variant under ``name`` (then ``model.variant: name`` builds it). Checkpoints
    store the name; a checkpoint of one variant is refused by a config of another."""
    if not isinstance(variant, Variant):
        raise TypeError(f"register_variant: expected a Variant, got {type(variant).__name__}")
    if name in VARIANTS and VARIANTS[name] != variant:
        raise ValueError(f"variant {name!r} is already registered")
    VARIANTS[name] = variant


def _merge_scenes(expert: Batch, learner: Batch | None):
    """Expert and learner scenes as one disjoint graph (expert agents first) carrying the
    attributes the VAE reads: ``past``, ``past_mask``, ``ctx``, ``edge_index``, ``edge_attr``."""
    if learner is None:
        return expert
    from torch_geometric.data import Data

    n_e = int(expert.past.shape[0])
    return Data(past=torch.cat([expert.past, learner.past]),
                past_mask=torch.cat([expert.past_mask, learner.past_mask]),
                ctx=torch.cat([expert.ctx, learner.ctx]),
                edge_index=torch.cat([expert.edge_index, learner.edge_index + n_e], dim=1),
                edge_attr=torch.cat([expert.edge_attr, learner.edge_attr]),
                num_nodes=n_e + int(learner.past.shape[0]))


def _mean_terms(terms: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-agent VAE terms -> scalars averaged over the agents (0 without agents)."""
    n = max(int(terms["kl"].shape[0]), 1)
    return {k: v.sum() / n for k, v in terms.items() if k not in ("past_mean", "past_log_std")}


def _grad_norm(params) -> torch.Tensor | None:
    norms = [p.grad.detach().norm(2) for p in params if p.grad is not None]
    if not norms:
        return None
    return torch.linalg.vector_norm(torch.stack(norms), 2)


def clip_per_network(networks: dict[str, torch.nn.Module], max_norm: float | None
                     ) -> dict[str, float]:
    """Clip each network's gradient norm to ``max_norm`` separately (None: no clipping).

    Returns ``{name: clip factor}``: the factor the gradients were multiplied by
    (``min(1, max_norm / norm)``; 1 = not clipped) for every network with gradients.
    """
    out = {}
    for name, net in networks.items():
        params = [p for p in net.parameters() if p.grad is not None]
        if not params:
            continue
        if max_norm is None or max_norm <= 0:
            out[name] = 1.0
            continue
        norm = float(torch.nn.utils.clip_grad_norm_(params, float(max_norm)))
        out[name] = min(1.0, float(max_norm) / (norm + 1e-6)) if math.isfinite(norm) else 0.0
    return out


def _fused_adam_applies(params: list[torch.Tensor], trainer=None) -> bool:
    """Whether Adam runs its fused kernel (one pass over each parameter, gradient and moment
    per step instead of ~10 element-wise ops; the same update up to float rounding): floating
    parameters on the CPU or a CUDA device, and no gradient scaler (fp16 AMP), which a fused
    Adam would let unscale the gradients only inside its step, after the per-network
    clipping (:meth:`LASILModule.configure_gradient_clipping`) has seen them scaled."""
    if not params or any(p.device.type not in ("cpu", "cuda") or not p.is_floating_point()
                         for p in params):
        return False
    plugin = getattr(trainer, "precision_plugin", None) if trainer is not None else None
    return getattr(plugin, "scaler", None) is None


def _keep_fused(optimizer: torch.optim.Optimizer) -> None:
    for group in optimizer.param_groups:
        group["fused"], group["foreach"] = True, None


def _cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bfloat16 matmuls natively on this CPU (AVX512-BF16 or AMX)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def warn_slow_precision(trainer) -> None:
    """Warn when a ``bf16`` precision would run on a CPU without native bfloat16 matmuls
    (no AVX512-BF16 / AMX: oneDNN emulates them): on this project's AVX2 machine a
    [4260, 512] x [512, 512] product ran at 1.2 GFLOP/s in bfloat16 against 115-119 in
    float32 in the same run, so such a run is two orders of magnitude slower, not faster.
    A warning, not an error: a correctness check in bf16 may still be wanted."""
    precision = str(getattr(trainer, "precision", "") or "")
    strategy = getattr(trainer, "strategy", None)
    device = getattr(strategy, "root_device", None)
    if not precision.startswith("bf16") or getattr(device, "type", None) != "cpu":
        return
    if _cpu_has_native_bf16():
        return
    warnings.warn(
        f"trainer.precision={precision!r} on a CPU without native bfloat16 matmuls "
        f"(capability {torch.backends.cpu.get_cpu_capability()}; no AVX512-BF16 or AMX): "
        "bfloat16 matmuls are emulated here and run ~100x slower than float32; use "
        "precision 32-true on this machine, bf16-mixed on a GPU or a CPU that has them",
        stacklevel=2)


def check_scene_matches(data_cfg, model_cfg) -> None:
    """Raise ``ValueError`` when the data module's scene config (``data_cfg``; ``None``: not
    known, nothing to check) builds scenes other than the model's (``model_cfg``); the origin
    noise is the model's own and not compared."""
    if data_cfg is None:
        return
    from dataclasses import fields

    diff = [f"{f.name}: data {getattr(data_cfg, f.name, None)!r} vs model "
            f"{getattr(model_cfg, f.name)!r}" for f in fields(model_cfg)
            if f.name != "origin_noise_std"
            and getattr(data_cfg, f.name, None) != getattr(model_cfg, f.name)]
    if diff:
        raise ValueError("the data module's scene settings differ from the model's ("
                         + ", ".join(diff) + "); set them once, under data. (lasil-pyg fit "
                         "links them to the model), or pass the same values to both")


class LASILModule(pl.LightningModule):
    """LASIL / BC / naive-VAE training of a traffic policy on scene graphs.

    Args:
        variant: a key of :data:`VARIANTS`: ``'lasil'``, ``'bc'`` or ``'naive_vae'`` (see the
            module docstring).
        hidden: hidden width of every EGAT stack.
        latent_dim: VAE latent size.
        num_layers: graph convolutions per network.
        conv: graph convolution (``'egat'`` or another name the models accept).
        conv_kwargs: extra keyword arguments of the convolution.
        lr: Adam learning rate (3e-4 in the paper).
        weight_decay: Adam weight decay.
        vae_lambda: weight ``lambda`` of the learner VAE term (1 in the paper).
        origin_noise_std: std (m) of the frame-origin noise of every agent, in the VAE's and
            the policy's training input and in the simulator (:attr:`scene_cfg`).
        augment_prob: share of expert agents whose state the policy sees VAE-augmented (the
            rest see their recorded state); 1.0, the paper's procedure, augments every agent.
        augment_sample: augment with a decoder sample (the paper) instead of its mean.
        cv_residual: the policy predicts its mean as a correction of the constant-velocity
            extrapolation of its (augmented) past (see :class:`GaussianPolicy`). Off by
            default: an error in the augmented last displacement is multiplied by the step
            index (10x at step 10); measured in README ("constant-velocity residual").
        n_past, n_future, n_waypoints, waypoint_spacing, radius, max_neighbors, self_loop,
            edge_heading: the :class:`~lasil_pyg.scene.SceneConfig` (:attr:`scene_cfg`). Under
            ``lasil-pyg fit`` they are set under ``data.`` (the data module owns them) and
            linked here; in Python pass the same values to both (:meth:`setup` checks).
        project, lqr, sample: simulator post-processing switches (:attr:`sim_cfg`): road
            projection, LQR smoothing, sampling (else the mean) of the policy's future.
        projection: ``'route'`` (the vehicle's own route corridor, default) or ``'road'``
            (nearest point of any road), see :mod:`lasil_pyg.sim.postprocess`.
        sim_kwargs: further :class:`~lasil_pyg.sim_config.SimConfig` fields.
        buffer_capacity: learner scenes kept in :attr:`learner_buffer`.
        learner_batch_size: learner scenes per VAE learner term.
        save_buffer: store the learner buffer in checkpoints (exact resume). Under DDP the
            checkpoint holds rank 0's buffer; after a resume every rank starts from it and the
            ranks diverge again at the next refill.
        seed: base seed of the learner-batch sampling.
    """

    def __init__(
        self,
        variant: str = "lasil",
        hidden: int = 512,
        latent_dim: int = 8,
        num_layers: int = 1,
        conv: str = "egat",
        conv_kwargs: dict[str, Any] | None = None,
        lr: float = 3e-4,
        weight_decay: float = 0.0,
        vae_lambda: float = 1.0,
        origin_noise_std: float = 2.0,
        augment_prob: float = 1.0,
        augment_sample: bool = True,
        cv_residual: bool = False,
        n_past: int = 10,
        n_future: int = 10,
        n_waypoints: int = 30,
        waypoint_spacing: float = 3.0,
        radius: float = 20.0,
        max_neighbors: int = 6,
        self_loop: bool = True,
        edge_heading: bool = False,
        project: bool = True,
        lqr: bool = True,
        sample: bool = True,
        projection: str = "route",
        sim_kwargs: dict[str, Any] | None = None,
        buffer_capacity: int = 2000,
        learner_batch_size: int = 4,
        save_buffer: bool = True,
        seed: int = 0,
    ):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"model.variant must be one of {tuple(VARIANTS)}, got {variant!r}")
        from lasil_pyg.validation import require_float, require_int

        for name, value, lo in (("hidden", hidden, 1), ("latent_dim", latent_dim, 1),
                                ("num_layers", num_layers, 1), ("n_past", n_past, 2),
                                ("n_future", n_future, 1), ("n_waypoints", n_waypoints, 1),
                                ("max_neighbors", max_neighbors, 0),
                                ("buffer_capacity", buffer_capacity, 1),
                                ("learner_batch_size", learner_batch_size, 1), ("seed", seed, 0)):
            require_int(value, f"model.{name}", lo)
        require_float(lr, "model.lr", 0.0, 10.0, lo_open=True)
        for name, value in (("weight_decay", weight_decay), ("vae_lambda", vae_lambda),
                            ("radius", radius)):
            require_float(value, f"model.{name}", 0.0)
        require_float(waypoint_spacing, "model.waypoint_spacing", 0.0, lo_open=True)
        if not (origin_noise_std >= 0 and math.isfinite(origin_noise_std)):
            raise ValueError(f"model.origin_noise_std must be finite and >= 0, got "
                             f"{origin_noise_std}")
        if not 0.0 <= augment_prob <= 1.0:
            raise ValueError(f"model.augment_prob must be in [0, 1], got {augment_prob}")
        self.save_hyperparameters()
        from lasil_pyg.scene import SceneConfig
        from lasil_pyg.sim_config import SimConfig

        self.variant = variant
        self.variant_spec = VARIANTS[variant]
        # The simulator builds its scenes with `scene_cfg`, origin noise included: the policy
        # acts, and the learner states the VAE learns from are recorded, in the frames it was
        # trained on. Expert scenes are built without noise (`expert_scene_cfg`, what the data
        # module uses); the module draws the noise itself (reframe) for the VAE and policy.
        self.scene_cfg = SceneConfig(n_past=n_past, n_future=n_future, n_waypoints=n_waypoints,
                                     waypoint_spacing=waypoint_spacing, radius=radius,
                                     max_neighbors=max_neighbors, self_loop=self_loop,
                                     origin_noise_std=float(origin_noise_std),
                                     edge_heading=edge_heading)
        self.expert_scene_cfg = replace(self.scene_cfg, origin_noise_std=0.0)
        self.layout = FeatureLayout(n_past=n_past, n_future=n_future, n_waypoints=n_waypoints,
                                    edge_heading=edge_heading)
        self.sim_cfg = SimConfig(project=project, lqr=lqr, sample=sample, projection=projection,
                                 **(sim_kwargs or {}))
        self.policy = GaussianPolicy(hidden, num_layers=num_layers, conv=conv,
                                     conv_kwargs=conv_kwargs, layout=self.layout,
                                     cv_residual=cv_residual)
        self.vae = self.variant_spec.build_vae(hidden, latent_dim, num_layers, conv, conv_kwargs,
                                               self.layout)
        self.learner_buffer = LearnerReplayBuffer(buffer_capacity)

    SHAPE_KEYS = _SHAPE_KEYS
    """Hyper-parameters a checkpoint must agree on with the config that loads it."""

    # ------------------------------------------------------------------ setup
    def setup(self, stage: str) -> None:
        """Refuse a data module whose scenes are laid out differently from the networks'.

        Under ``lasil-pyg fit`` the link ``data.* -> model.*`` makes them equal; in Python
        the data module (its ``scene_cfg``) and this module are configured separately.
        Also warns about a bf16 precision on a CPU without native bfloat16
        (:func:`warn_slow_precision`).
        """
        dm = getattr(self.trainer, "datamodule", None)
        check_scene_matches(getattr(dm, "scene_cfg", None), self.expert_scene_cfg)
        warn_slow_precision(self.trainer)

    # ------------------------------------------------------------------ properties
    @property
    def uses_vae(self) -> bool:
        return self.vae is not None

    @property
    def uses_learner(self) -> bool:
        """Whether training needs learner rollouts (the learner VAE term is active)."""
        return self.vae is not None and self.hparams.vae_lambda > 0

    # ------------------------------------------------------------------ losses
    def noisy_frames(self, batch: Batch, generator: torch.Generator | None = None) -> Batch:
        """``batch`` with every agent's frame origin re-drawn around its recorded current
        position (``origin_noise_std``); ``batch`` itself when the noise is 0."""
        from lasil_pyg.scene import reframe

        std = float(self.hparams.origin_noise_std)
        return reframe(batch, std, generator) if std > 0 else batch

    def policy_input(self, batch: Batch, augment: bool = True, noise: bool = True,
                     past: torch.Tensor | None = None,
                     generator: torch.Generator | None = None) -> Batch:
        """The policy's view of an expert batch.

        With ``augment`` (and a VAE) the agents' states are VAE-augmented: ``past`` [N, P, 2]
        (m, in ``batch``'s frames; drawn with ``vae.augment`` when None) replaces the recorded
        past and the frame is re-centred on its last point, the augmented current position,
        plus fresh origin noise (``noise``). ``bc`` only re-draws the noise. The recorded
        future stays the target. ``augment=False, noise=False`` returns ``batch`` itself.
        """
        from lasil_pyg.scene import reframe

        std = float(self.hparams.origin_noise_std) if noise else 0.0
        if not augment or self.vae is None:
            past = None
        elif past is None:
            past = self.vae.augment(batch, generator=generator,
                                    sample_decoder=bool(self.hparams.get("augment_sample",
                                                                         True)))
        if past is not None:
            past = past.detach()
        prob = float(self.hparams.get("augment_prob", 1.0))
        if past is not None and prob < 1.0:
            # Bernoulli per agent, reproducible per step (same generator rule as the learner batch)
            u = torch.rand(past.shape[0], generator=self._learner_generator()).to(past.device)
            keep_aug = (u < prob).view(-1, 1, 1)
            past = torch.where(keep_aug, past, batch.past)
        if past is None and std == 0.0:
            return batch
        return reframe(batch, std, generator, past=past, recentre=True)

    def policy_nll(self, batch: Batch) -> torch.Tensor:
        mean, scale_tril = self.policy(batch)
        return type(self.policy).nll(mean, scale_tril, batch.future, batch.future_mask)

    def _learner_generator(self) -> torch.Generator:
        # Distinct per rank and step, reproducible after resume (no hidden RNG state).
        seed = (int(self.hparams.seed) * 1_000_003 + int(self.global_rank)) * 1_000_003
        return torch.Generator().manual_seed((seed + int(self.global_step)) % (2**63 - 1))

    def compute_losses(self, batch: Batch, learner: Batch | None = None,
                       augment: bool = True, noise: bool = True,
                       generator: torch.Generator | None = None,
                       diagnostics: bool = False) -> dict[str, torch.Tensor]:
        """All loss terms (``loss`` = policy NLL + L_VAE) for an expert batch (frames without
        noise, as the data module builds them) and an optional learner batch (simulator
        scenes, which carry the noise already).

        One VAE forward serves the whole step: the expert (in freshly perturbed frames,
        ``noise``) and learner scenes go through the encoder and decoder as one disjoint graph
        (per-agent terms split afterwards, so each loss is averaged over its own agents), and
        the policy's augmented past is drawn from that forward's expert reconstruction
        (``z ~ q(z | s_p, s_c)``, then a decoder sample, as :meth:`vae.augment` does).
        ``generator`` drives the origin noise and the VAE's sampling (None: torch's global
        RNG, seeded by ``seed_everything``). With ``diagnostics``, ``diag/*`` entries report
        the VAE's reconstruction error (m) per past step, the displacement of the augmented
        current position and the policy's predicted std per future step.
        """
        out: dict[str, torch.Tensor] = {}
        aug_past = None
        vae_terms = None
        framed = self.noisy_frames(batch, generator) if noise else batch
        if self.vae is not None:
            n_e = int(framed.past.shape[0])
            terms = self.vae.loss_terms(_merge_scenes(framed, learner), generator=generator)
            mask = framed.past_mask.unsqueeze(-1).to(terms["past_mean"].dtype)
            mean = terms["past_mean"][:n_e].detach()
            if augment:
                aug_past = mean
                if bool(self.hparams.get("augment_sample", True)):
                    aug_past = self.vae.sample_past(mean, terms["past_log_std"][:n_e].detach(),
                                                    generator)
                aug_past = aug_past * mask
            if diagnostics:
                out.update(self._vae_diagnostics(framed, mean, aug_past))
            vae_terms = [_mean_terms({k: v[:n_e] for k, v in terms.items()})]
            if learner is not None:
                vae_terms.append(_mean_terms({k: v[n_e:] for k, v in terms.items()}))
        # the expert frames already carry fresh noise: only an augmented state is re-framed
        pol_in = (self.policy_input(framed, True, noise, past=aug_past, generator=generator)
                  if aug_past is not None else framed)
        mean_f, tril = self.policy(pol_in)
        out["policy_nll"] = type(self.policy).nll(mean_f, tril, pol_in.future,
                                                  pol_in.future_mask)
        if diagnostics and mean_f.shape[0]:
            # per-axis std of each future step: sqrt(trace(L L^T) / 2)
            sd = tril.detach().square().sum((-1, -2)).div(2).sqrt().mean(0)
            for k, v in enumerate(sd):
                out[f"diag/policy_std_m_step{k + 1:02d}"] = v
        loss = out["policy_nll"]
        if vae_terms is not None:
            e = vae_terms[0]
            out.update({f"vae_expert_{k}": v for k, v in e.items() if k not in ("recon_nll",
                                                                               "kl")})
            out["vae_expert_recon"], out["vae_expert_kl"] = e["recon_nll"], e["kl"]
            vae = e["recon_nll"] + e["kl"]
            if learner is not None:
                lt = vae_terms[1]
                out.update({f"vae_learner_{k}": v for k, v in lt.items()
                            if k not in ("recon_nll", "kl")})
                out["vae_learner_recon"], out["vae_learner_kl"] = lt["recon_nll"], lt["kl"]
                vae = vae + float(self.hparams.vae_lambda) * (lt["recon_nll"] + lt["kl"])
            out["vae"] = vae
            loss = loss + vae
        out["loss"] = loss
        return out

    def _vae_diagnostics(self, framed: Batch, mean: torch.Tensor,
                         aug: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """Reconstruction error (m) per past step (``t-3.6s`` .. ``t-0.0s``), and the
        displacement (m) and velocity error (m/s) of the augmented current position."""
        out: dict[str, torch.Tensor] = {}
        m = framed.past_mask
        if m.shape[0] == 0:
            return out
        err = (mean - framed.past).norm(dim=-1)  # [N, P]
        cnt = m.sum(0).clamp_min(1)
        per_step = (err * m).sum(0) / cnt
        P = m.shape[1]
        for k in range(P):
            out[f"diag/vae_err_m_t-{(P - 1 - k) * STEP_DT:.1f}s"] = per_step[k]
        if aug is not None:
            out["diag/aug_displacement_m"] = (aug[:, -1] - framed.past[:, -1]).norm(dim=-1).mean()
            both = m[:, -2:].all(1)
            if bool(both.any()):
                dv = ((aug[:, -1] - aug[:, -2]) - (framed.past[:, -1] - framed.past[:, -2]))
                out["diag/aug_velocity_err_mps"] = dv.norm(dim=-1)[both].mean() / STEP_DT
        return out

    # ------------------------------------------------------------------ steps
    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        learner = None
        if self.uses_learner and len(self.learner_buffer) > 0:
            learner = self.learner_buffer.sample(int(self.hparams.learner_batch_size),
                                                 self._learner_generator()).to(self.device)
        losses = self.compute_losses(batch, learner, diagnostics=True)
        n = int(batch.num_nodes)
        self.log_dict({(k if k.startswith("diag/") else f"train/{k}"): v.detach()
                       for k, v in losses.items() if k != "loss"}, batch_size=n)
        self.log("train/loss", losses["loss"].detach(), batch_size=n, prog_bar=True)
        self.log("train/agents", float(n), batch_size=1)
        if self.uses_learner:
            self.log("train/learner_buffer", float(len(self.learner_buffer)), batch_size=1)
            self.log("train/learner_term", float(learner is not None), batch_size=1)
        return losses["loss"]

    def _eval_step(self, batch: Batch, batch_idx: int, prefix: str) -> torch.Tensor:
        # Expert input in perturbed frames as in simulation (fixed noise per batch, so the
        # numbers are comparable across validations), no augmentation: the policy's NLL in
        # the frames it acts in, and the VAE's loss on the frames it was trained on.
        g = torch.Generator(device=batch.past.device).manual_seed(10_007 + int(batch_idx))
        losses = self.compute_losses(batch, None, augment=False, noise=True, generator=g)
        n = int(batch.num_nodes)
        self.log_dict({f"{prefix}/{k}": v for k, v in losses.items()}, batch_size=n,
                      sync_dist=True)
        return losses["loss"]

    def validation_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, batch_idx, "val")

    def test_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, batch_idx, "test")

    def on_before_optimizer_step(self, optimizer) -> None:
        # Unclipped norms (Lightning clips after this hook).
        norms = {"grad_norm/policy": _grad_norm(self.policy.parameters())}
        if self.vae is not None:
            norms["grad_norm/vae"] = _grad_norm(self.vae.parameters())
        self.log_dict({k: v for k, v in norms.items() if v is not None}, batch_size=1)

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None,
                                    gradient_clip_algorithm=None) -> None:
        """Clip the policy's and the VAE's gradients separately (see the module docstring);
        logs ``clip_factor/policy`` and ``clip_factor/vae``."""
        if gradient_clip_algorithm not in (None, "norm"):
            raise ValueError("LASILModule clips each network by its gradient norm; "
                             f"trainer.gradient_clip_algorithm {gradient_clip_algorithm!r} is "
                             "not supported (use 'norm')")
        nets = {"policy": self.policy}
        if self.vae is not None:
            nets["vae"] = self.vae
        factors = clip_per_network(nets, gradient_clip_val)
        self.log_dict({f"clip_factor/{k}": v for k, v in factors.items()}, batch_size=1)

    def configure_optimizers(self):
        params = list(self.parameters())
        fused = _fused_adam_applies(params, self._trainer)
        opt = torch.optim.Adam(params, lr=float(self.hparams.lr),
                               weight_decay=float(self.hparams.weight_decay), fused=fused)
        if fused:
            # an optimizer state saved without the flag (older checkpoints) keeps the kernel
            opt.register_load_state_dict_post_hook(_keep_fused)
        return opt

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["lasil_pyg"] = {
            "module": "lasil",
            "class_path": f"{type(self).__module__}.{type(self).__qualname__}",
            "variant": self.variant,
            "model_format": MODEL_FORMAT,
            "feature_layout": self.layout.to_dict(),
            "learner_buffer": (self.learner_buffer.state_dict()
                               if self.hparams.save_buffer else None),
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        from lasil_pyg.model_meta import check_checkpoint_meta

        # refuses another training module, an older model format (2: the VAE decoder reads
        # the past mask), another variant, feature layout or network shape
        meta = check_checkpoint_meta(checkpoint, module="lasil", variant=self.variant,
                                     model_format=MODEL_FORMAT, layout=self.layout,
                                     hparams=self.hparams, shape_keys=_SHAPE_KEYS)
        if meta.get("learner_buffer") is not None:
            self.learner_buffer.load_state_dict(meta["learner_buffer"])
