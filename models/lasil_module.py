"""``LASILModule``: co-training of the scene VAE and the Gaussian policy (LASIL).

Per training step (``B`` expert scenes, ``N`` agents):

1. **Policy.** The VAE augments the expert past (``vae.augment``, detached), the frame
   origin is re-perturbed around the augmented current position (:func:`lasil_pyg.scene.reframe`),
   and the policy predicts the future from ``(augmented s_p, s_c)``; its loss is the
   Gaussian NLL of the expert's recorded future.
2. **VAE.** ``L_VAE = L(expert s_p | s_c) + lambda * L(learner s_p | s_c)``, each term the
   reconstruction NLL + KL, the learner scenes drawn from :attr:`LASILModule.learner_buffer`
   (filled by :class:`lasil_pyg.callbacks.LearnerRolloutCallback`).

Variants (config, not code forks):

============ ================================ =====================================
variant      VAE                              policy input
============ ================================ =====================================
``lasil``    ``ContextConditionedVAE``        VAE-augmented past, re-perturbed origin
``naive_vae`` ``NaiveVAE`` (no conditioning)  same
``bc``       none                             expert past, re-perturbed origin
============ ================================ =====================================

The two remaining ablations of the paper (no projection, no LQR) are the simulator
post-processing switches ``project`` / ``lqr`` (:attr:`sim_cfg`), used by the learner
rollouts during training and by evaluation.

One Adam optimiser over both parameter sets: the policy only sees the *detached* augmented
past, so the policy and VAE losses share no parameters and one Adam over the union is
exactly two Adams with the same learning rate (Adam's update is per parameter), while
Lightning's automatic optimisation, gradient clipping and checkpointing stay simple.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from torch_geometric.data import Batch

from lasil_pyg.datamodules.replay import LearnerReplayBuffer
from lasil_pyg.features import FeatureLayout

VARIANTS = ("lasil", "bc", "naive_vae")

# Hyper-parameters that fix the network shapes: a checkpoint must agree on them.
_SHAPE_KEYS = ("variant", "hidden", "latent_dim", "num_layers", "conv", "n_past", "n_future",
               "n_waypoints", "edge_heading")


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
    return {k: v.sum() / n for k, v in terms.items() if k != "past_mean"}


def _grad_norm(params) -> torch.Tensor | None:
    norms = [p.grad.detach().norm(2) for p in params if p.grad is not None]
    if not norms:
        return None
    return torch.linalg.vector_norm(torch.stack(norms), 2)


class LASILModule(pl.LightningModule):
    """LASIL / BC / naive-VAE training of a traffic policy on scene graphs.

    Args:
        variant: ``'lasil'``, ``'bc'`` or ``'naive_vae'`` (see module docstring).
        hidden: hidden width of every EGAT stack.
        latent_dim: VAE latent size.
        num_layers: graph convolutions per network.
        conv: graph convolution (``'egat'`` or another name the models accept).
        conv_kwargs: extra keyword arguments of the convolution.
        lr: Adam learning rate (3e-4 in the paper).
        weight_decay: Adam weight decay.
        vae_lambda: weight ``lambda`` of the learner VAE term (1 in the paper).
        origin_noise_std: std (m) of the frame-origin noise re-drawn for the policy input.
        augment_prob: share of expert agents whose past the policy sees VAE-augmented (the
            rest see their recorded past); 1.0, the paper's procedure, augments every agent.
        n_past, n_future, n_waypoints, waypoint_spacing, radius, max_neighbors, self_loop,
            edge_heading: the :class:`~lasil_pyg.scene.SceneConfig` (:attr:`scene_cfg`).
        project, lqr, sample: simulator post-processing switches (:attr:`sim_cfg`): road
            projection, LQR smoothing, sampling (else the mean) of the policy's future.
        sim_kwargs: further :class:`~lasil_pyg.sim.SimConfig` fields.
        buffer_capacity: learner scenes kept in :attr:`learner_buffer`.
        learner_batch_size: learner scenes per VAE learner term.
        save_buffer: store the learner buffer in checkpoints (exact resume). Under DDP the
            checkpoint holds rank 0's buffer; after a resume every rank starts from it and the
            ranks diverge again at the next refill.
        seed: base seed of the learner-batch sampling.
    """

    def __init__(
        self,
        variant: Literal["lasil", "bc", "naive_vae"] = "lasil",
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
        sim_kwargs: dict[str, Any] | None = None,
        buffer_capacity: int = 2000,
        learner_batch_size: int = 4,
        save_buffer: bool = True,
        seed: int = 0,
    ):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"model.variant must be one of {VARIANTS}, got {variant!r}")
        if not (origin_noise_std >= 0 and math.isfinite(origin_noise_std)):
            raise ValueError(f"model.origin_noise_std must be finite and >= 0, got "
                             f"{origin_noise_std}")
        if not 0.0 <= augment_prob <= 1.0:
            raise ValueError(f"model.augment_prob must be in [0, 1], got {augment_prob}")
        self.save_hyperparameters()
        from lasil_pyg.models.policy import GaussianPolicy
        from lasil_pyg.scene import SceneConfig
        from lasil_pyg.sim.simulator import SimConfig

        self.variant = variant
        # Expert scenes and simulator scenes are built without origin noise; the module
        # re-draws it (reframe) for the policy input during training only.
        self.scene_cfg = SceneConfig(n_past=n_past, n_future=n_future, n_waypoints=n_waypoints,
                                     waypoint_spacing=waypoint_spacing, radius=radius,
                                     max_neighbors=max_neighbors, self_loop=self_loop,
                                     origin_noise_std=0.0, edge_heading=edge_heading)
        self.layout = FeatureLayout(n_past=n_past, n_future=n_future, n_waypoints=n_waypoints,
                                    edge_heading=edge_heading)
        self.sim_cfg = SimConfig(project=project, lqr=lqr, sample=sample, **(sim_kwargs or {}))
        self.policy = GaussianPolicy(hidden, num_layers=num_layers, conv=conv,
                                     conv_kwargs=conv_kwargs, layout=self.layout)
        self.vae = None
        if variant != "bc":
            from lasil_pyg.models.vae import ContextConditionedVAE, NaiveVAE

            cls = ContextConditionedVAE if variant == "lasil" else NaiveVAE
            self.vae = cls(hidden, latent_dim=latent_dim, num_layers=num_layers, conv=conv,
                           conv_kwargs=conv_kwargs, layout=self.layout)
        self.learner_buffer = LearnerReplayBuffer(buffer_capacity)

    # ------------------------------------------------------------------ properties
    @property
    def uses_vae(self) -> bool:
        return self.vae is not None

    @property
    def uses_learner(self) -> bool:
        """Whether training needs learner rollouts (the learner VAE term is active)."""
        return self.vae is not None and self.hparams.vae_lambda > 0

    # ------------------------------------------------------------------ losses
    def policy_input(self, batch: Batch, augment: bool = True, noise: bool = True,
                     past: torch.Tensor | None = None) -> Batch:
        """The policy's view of an expert batch: VAE-augmented past (detached) and a freshly
        perturbed origin (``origin_noise_std``); ``bc`` only re-perturbs. ``past`` [N, P, 2]
        (m) is an augmented past drawn already (:meth:`compute_losses` takes it from the
        VAE's expert forward); it replaces the ``vae.augment`` call."""
        from lasil_pyg.scene import reframe

        std = float(self.hparams.origin_noise_std) if noise else 0.0
        if past is not None:
            past = past.detach() if augment else None
        elif augment and self.vae is not None:
            with torch.no_grad():
                past = self.vae.augment(batch).detach()
        prob = float(self.hparams.get("augment_prob", 1.0))
        if past is not None and prob < 1.0:
            # Bernoulli per agent, reproducible per step (same generator rule as the learner batch)
            u = torch.rand(past.shape[0], generator=self._learner_generator()).to(past.device)
            keep_aug = (u < prob).view(-1, 1, 1)
            past = torch.where(keep_aug, past, batch.past)
        if past is None and std == 0.0:
            return batch
        return reframe(batch, std, past=past)

    def policy_nll(self, batch: Batch) -> torch.Tensor:
        mean, scale_tril = self.policy(batch)
        return type(self.policy).nll(mean, scale_tril, batch.future, batch.future_mask)

    def _learner_generator(self) -> torch.Generator:
        # Distinct per rank and step, reproducible after resume (no hidden RNG state).
        seed = (int(self.hparams.seed) * 1_000_003 + int(self.global_rank)) * 1_000_003
        return torch.Generator().manual_seed((seed + int(self.global_step)) % (2**63 - 1))

    def compute_losses(self, batch: Batch, learner: Batch | None = None,
                       augment: bool = True, noise: bool = True) -> dict[str, torch.Tensor]:
        """All loss terms (``loss`` = policy NLL + L_VAE) for an expert batch and an
        optional learner batch.

        One VAE forward serves the whole step: the expert and learner scenes go through the
        encoder and decoder as one disjoint graph (per-agent terms split afterwards, so each
        loss is still averaged over its own agents), and the policy's augmented past is the
        detached decoder mean of that forward's expert ``z ~ q(z | s_p, s_c)``, which is
        exactly a :meth:`~lasil_pyg.models.vae.ContextConditionedVAE.augment` sample.
        """
        out: dict[str, torch.Tensor] = {}
        aug_past = None
        vae_terms = None
        if self.vae is not None:
            n_e = int(batch.past.shape[0])
            terms = self.vae.loss_terms(_merge_scenes(batch, learner))
            if augment:
                mask = batch.past_mask.unsqueeze(-1).to(terms["past_mean"].dtype)
                aug_past = (terms["past_mean"][:n_e] * mask).detach()
            vae_terms = [_mean_terms({k: v[:n_e] for k, v in terms.items()})]
            if learner is not None:
                vae_terms.append(_mean_terms({k: v[n_e:] for k, v in terms.items()}))
        out["policy_nll"] = self.policy_nll(self.policy_input(batch, augment, noise,
                                                              past=aug_past))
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

    # ------------------------------------------------------------------ steps
    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        learner = None
        if self.uses_learner and len(self.learner_buffer) > 0:
            learner = self.learner_buffer.sample(int(self.hparams.learner_batch_size),
                                                 self._learner_generator()).to(self.device)
        losses = self.compute_losses(batch, learner)
        n = int(batch.num_nodes)
        self.log_dict({f"train/{k}": v.detach() for k, v in losses.items() if k != "loss"},
                      batch_size=n)
        self.log("train/loss", losses["loss"].detach(), batch_size=n, prog_bar=True)
        self.log("train/agents", float(n), batch_size=1)
        if self.uses_learner:
            self.log("train/learner_buffer", float(len(self.learner_buffer)), batch_size=1)
            self.log("train/learner_term", float(learner is not None), batch_size=1)
        return losses["loss"]

    def _eval_step(self, batch: Batch, prefix: str) -> torch.Tensor:
        # Clean expert input (no augmentation, no origin noise): the policy's real NLL.
        losses = self.compute_losses(batch, None, augment=False, noise=False)
        n = int(batch.num_nodes)
        self.log_dict({f"{prefix}/{k}": v for k, v in losses.items()}, batch_size=n,
                      sync_dist=True)
        return losses["loss"]

    def validation_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, "val")

    def test_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, "test")

    def on_before_optimizer_step(self, optimizer) -> None:
        # Unclipped norms (Lightning clips after this hook).
        norms = {"grad_norm/policy": _grad_norm(self.policy.parameters())}
        if self.vae is not None:
            norms["grad_norm/vae"] = _grad_norm(self.vae.parameters())
        self.log_dict({k: v for k, v in norms.items() if v is not None}, batch_size=1)

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=float(self.hparams.lr),
                                weight_decay=float(self.hparams.weight_decay))

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["lasil_pyg"] = {
            "variant": self.variant,
            "feature_layout": self.layout.to_dict(),
            "learner_buffer": (self.learner_buffer.state_dict()
                               if self.hparams.save_buffer else None),
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        meta = checkpoint.get("lasil_pyg")
        if meta is None:
            raise ValueError("checkpoint: not a lasil-pyg LASILModule checkpoint "
                             "(no 'lasil_pyg' entry)")
        if meta.get("variant") != self.variant:
            raise ValueError(f"checkpoint: trained as variant {meta.get('variant')!r}, but the "
                             f"config builds variant {self.variant!r}; use the config of that "
                             "run (or start a new run without --ckpt_path)")
        self.layout.check_compatible(meta.get("feature_layout", {}), "checkpoint")
        stored = checkpoint.get("hyper_parameters", {})
        diff = {k: (stored.get(k), self.hparams.get(k)) for k in _SHAPE_KEYS
                if k in stored and stored.get(k) != self.hparams.get(k)}
        if diff:
            lines = ", ".join(f"{k}: checkpoint {a!r} vs config {b!r}"
                              for k, (a, b) in diff.items())
            raise ValueError(f"checkpoint: model shape differs from the config ({lines})")
        if meta.get("learner_buffer") is not None:
            self.learner_buffer.load_state_dict(meta["learner_buffer"])
