"""``RLModule``: the paper's reinforcement-learning baselines, trained with IPPO.

One policy and one critic are shared by all vehicles (parameter sharing), both EGAT networks
on the same scene graphs as LASIL (the policy is the same :class:`GaussianPolicy`, so a GNN
change reaches every method). Training alternates, as Lightning steps:

1. **Collection** (:class:`lasil_pyg.callbacks.OnPolicyRolloutCallback`, every
   ``every_n_steps`` steps): closed-loop episodes in the simulator without on-road projection
   and LQR ("we do not apply on-road projection and LQR for baselines"); each acting vehicle's
   transition is stored on its node of the step's scene graph (:mod:`lasil_pyg.rl.buffer`)
   with its reward (:mod:`lasil_pyg.rl.rewards`) and GAE advantage
   (:func:`lasil_pyg.rl.advantages.agent_gae`).
2. **Update** (every training step): a minibatch of stored scenes, TorchRL's ``ClipPPOLoss``
   (clipped surrogate, critic loss, entropy bonus, approximate KL) on the policy's and the
   critic's outputs for it; plus, per variant, the BC term (expert NLL) and the GAIL
   discriminator's loss on expert vs learner (state, action) pairs.

**Action.** The policy's Gaussian over the next position (future step 1, agent frame, m):
``a ~ N(mu_1, L_1 L_1^T)``; its log-probability is that 2-D density. The simulator moves the
vehicle to ``a`` (the plan handed to :meth:`Simulator.step` is ``a`` followed by the mean of
steps 2..F, which nothing reads without projection and LQR).

Variants (:data:`RL_VARIANTS`, a registry of :class:`RLVariant`):

=========== ======================================= ========= =============
variant     reward                                  BC term   discriminator
=========== ======================================= ========= =============
``marl``    displacement + off-road + terminal      no        no
``marl_bc`` same                                    yes (1)   no
``ps_gail`` GAIL ``-log(1 - D(s, a))``              no        yes
``rail``    GAIL + displacement/off-road/terminal   no        yes
=========== ======================================= ========= =============

Optimisation: one Adam with a parameter group per network (policy, critic, discriminator;
the discriminator's learning rate is its own, 3e-4 in the paper); the three losses share no
parameters, so this is three Adams.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor
from torch_geometric.data import Batch

from lasil_pyg.constants import POS_SCALE_M
from lasil_pyg.rl.buffer import RolloutBuffer
from lasil_pyg.rl.rewards import RewardWeights, discriminator_loss

RL_MODEL_FORMAT = 1
_SHAPE_KEYS = ("variant", "hidden", "num_layers", "conv", "n_past", "n_future", "n_waypoints",
               "edge_heading")


@dataclass(frozen=True)
class RLVariant:
    """One RL baseline: its reward weights and whether it adds a BC term."""

    rewards: RewardWeights
    bc_weight: float = 0.0
    label: str = ""


RL_VARIANTS: dict[str, RLVariant] = {
    "marl": RLVariant(RewardWeights(), label="MARL"),
    "marl_bc": RLVariant(RewardWeights(), bc_weight=1.0, label="MARL+BC"),
    "ps_gail": RLVariant(RewardWeights(displacement=0.0, offroad=0.0, terminal=0.0, gail=1.0),
                         label="PS-GAIL"),
    "rail": RLVariant(RewardWeights(gail=1.0), label="RAIL"),
}
"""The paper's RL rows (supplement): registering a new entry adds a variant."""


class _Identity(torch.nn.Module):
    def forward(self, x: Tensor) -> Tensor:
        return x


def _ppo_loss(clip_epsilon: float, entropy_coeff: float, critic_coeff: float):
    """TorchRL's ``ClipPPOLoss`` over precomputed distribution parameters.

    The graph networks run outside the loss (a scene batch is not a flat tensordict); the
    loss gets their outputs under ``loc`` / ``scale_tril`` (the action's Gaussian) and
    ``value`` (the critic), with gradients attached, and does the rest: importance ratio,
    clipping, entropy bonus, critic regression, approximate KL.
    """
    from tensordict.nn import (
        ProbabilisticTensorDictModule,
        ProbabilisticTensorDictSequential,
        TensorDictModule,
    )
    from torch.distributions import MultivariateNormal
    from torchrl.objectives import ClipPPOLoss

    actor = ProbabilisticTensorDictSequential(
        TensorDictModule(_Identity(), in_keys=["loc"], out_keys=["action_loc"]),
        ProbabilisticTensorDictModule(in_keys={"loc": "action_loc", "scale_tril": "scale_tril"},
                                      out_keys=["action"], distribution_class=MultivariateNormal,
                                      return_log_prob=True))
    critic = TensorDictModule(_Identity(), in_keys=["value"], out_keys=["state_value"])
    return ClipPPOLoss(actor, critic, clip_epsilon=clip_epsilon, entropy_coeff=entropy_coeff,
                       critic_coeff=critic_coeff, normalize_advantage=True)


class RLModule(pl.LightningModule):
    """IPPO training of the paper's RL baselines on scene graphs.

    Args:
        variant: a key of :data:`RL_VARIANTS` (``marl``, ``marl_bc``, ``ps_gail``, ``rail``).
        hidden, num_layers, conv, conv_kwargs: EGAT networks (policy, critic, discriminator).
        lr: Adam learning rate of the policy and the critic.
        disc_lr: Adam learning rate of the discriminator (3e-4 in the paper).
        gamma, gae_lambda: discount and GAE lambda.
        clip_epsilon, entropy_coeff, critic_coeff: ``ClipPPOLoss`` (TorchRL's defaults
            for the clip and the entropy bonus; advantages normalised per minibatch).
        minibatch_scenes: stored scenes per PPO minibatch (one minibatch per training step).
        origin_noise_std: frame-origin noise (m) of the scenes, as in LASIL.
        n_past, n_future, n_waypoints, waypoint_spacing, radius, max_neighbors, self_loop,
            edge_heading: the :class:`~lasil_pyg.scene.SceneConfig` (:attr:`scene_cfg`).
        sim_kwargs: further :class:`~lasil_pyg.sim_config.SimConfig` fields of the
            collection simulator (projection and LQR are always off for the baselines).
        reward_weights: override the variant's :class:`RewardWeights` fields.
        bc_weight: override the variant's BC weight.
        policy_head_gain: the policy's output layer is scaled by this at initialisation (the
            usual PPO initialisation of the action head, e.g. Stable-Baselines3's gain 0.01):
            first actions near the frame origin with ~1 m std. With PyTorch's default init
            the means are random offsets of ~10 m and 79 % of the first episode's
            transitions end off the road (measured on the bench town, hidden 128).
        seed: base seed of the minibatch sampling.
    """

    def __init__(
        self,
        variant: str = "marl",
        hidden: int = 512,
        num_layers: int = 1,
        conv: str = "egat",
        conv_kwargs: dict[str, Any] | None = None,
        lr: float = 3e-4,
        disc_lr: float = 3e-4,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_epsilon: float = 0.2,
        entropy_coeff: float = 0.01,
        critic_coeff: float = 1.0,
        minibatch_scenes: int = 8,
        origin_noise_std: float = 2.0,
        n_past: int = 10,
        n_future: int = 10,
        n_waypoints: int = 30,
        waypoint_spacing: float = 3.0,
        radius: float = 20.0,
        max_neighbors: int = 6,
        self_loop: bool = True,
        edge_heading: bool = False,
        sim_kwargs: dict[str, Any] | None = None,
        reward_weights: dict[str, float] | None = None,
        bc_weight: float | None = None,
        policy_head_gain: float = 0.01,
        seed: int = 0,
    ):
        super().__init__()
        if variant not in RL_VARIANTS:
            raise ValueError(f"model.variant must be one of {tuple(RL_VARIANTS)}, got "
                             f"{variant!r}")
        from lasil_pyg.validation import require_float, require_int

        for name, value, lo in (("hidden", hidden, 1), ("num_layers", num_layers, 1),
                                ("minibatch_scenes", minibatch_scenes, 1), ("seed", seed, 0)):
            require_int(value, f"model.{name}", lo)
        require_float(lr, "model.lr", 0.0, 10.0, lo_open=True)
        require_float(disc_lr, "model.disc_lr", 0.0, 10.0, lo_open=True)
        require_float(gamma, "model.gamma", 0.0, 1.0)
        require_float(gae_lambda, "model.gae_lambda", 0.0, 1.0)
        require_float(clip_epsilon, "model.clip_epsilon", 0.0, lo_open=True)
        for name, value in (("entropy_coeff", entropy_coeff), ("critic_coeff", critic_coeff),
                            ("origin_noise_std", origin_noise_std)):
            require_float(value, f"model.{name}", 0.0)
        self.save_hyperparameters()
        from lasil_pyg.models.egat import EGAT
        from lasil_pyg.models.policy import GaussianPolicy
        from lasil_pyg.scene import SceneConfig
        from lasil_pyg.sim_config import SimConfig

        spec = RL_VARIANTS[variant]
        self.variant = variant
        self.rewards = replace(spec.rewards, **(reward_weights or {}))
        self.bc_weight = float(spec.bc_weight if bc_weight is None else bc_weight)
        self.scene_cfg = SceneConfig(n_past=n_past, n_future=n_future, n_waypoints=n_waypoints,
                                     waypoint_spacing=waypoint_spacing, radius=radius,
                                     max_neighbors=max_neighbors, self_loop=self_loop,
                                     origin_noise_std=float(origin_noise_std),
                                     edge_heading=edge_heading)
        self.expert_scene_cfg = replace(self.scene_cfg, origin_noise_std=0.0)
        self.layout = self.scene_cfg.layout
        kw = {k: v for k, v in (sim_kwargs or {}).items() if k not in ("project", "lqr")}
        self.sim_cfg = SimConfig(project=False, lqr=False, sample=True, **kw)
        lay = self.layout
        self.policy = GaussianPolicy(hidden, num_layers=num_layers, conv=conv,
                                     conv_kwargs=conv_kwargs, layout=lay, cv_residual=False)
        with torch.no_grad():
            last = [m for m in self.policy.net.head.modules() if isinstance(m, torch.nn.Linear)][-1]
            last.weight.mul_(float(policy_head_gain))
            last.bias.mul_(float(policy_head_gain))
        self.critic = EGAT(lay.past_dim + lay.ctx_dim, hidden, 1, lay.edge_dim,
                           num_layers=num_layers, conv=conv, conv_kwargs=conv_kwargs)
        self.discriminator = None
        if self.rewards.uses_discriminator:
            self.discriminator = EGAT(lay.past_dim + lay.ctx_dim + 2, hidden, 1, lay.edge_dim,
                                      num_layers=num_layers, conv=conv,
                                      conv_kwargs=conv_kwargs)
        self.ppo_loss = _ppo_loss(float(clip_epsilon), float(entropy_coeff),
                                  float(critic_coeff))
        self.rollouts = RolloutBuffer()

    SHAPE_KEYS = _SHAPE_KEYS
    """Hyper-parameters a checkpoint must agree on with the config that loads it."""

    def setup(self, stage: str) -> None:
        """Refuse a data module whose scenes are laid out differently from the networks'
        (``lasil-pyg fit`` links them; in Python they are configured separately); warn about
        a bf16 precision on a CPU without native bfloat16 (``warn_slow_precision``)."""
        from lasil_pyg.models.lasil_module import check_scene_matches, warn_slow_precision

        dm = getattr(self.trainer, "datamodule", None)
        check_scene_matches(getattr(dm, "scene_cfg", None), self.expert_scene_cfg)
        warn_slow_precision(self.trainer)

    # ----------------------------------------------------------------- networks
    def value(self, data) -> Tensor:
        """[N] critic value of every agent of a scene (batch)."""
        from lasil_pyg.models.egat import scene_edge_inputs, scene_node_inputs

        x = scene_node_inputs(data, None, self.layout)
        return self.critic(x, data.edge_index, scene_edge_inputs(data.edge_attr)).squeeze(-1)

    def discriminator_logit(self, data, action: Tensor) -> Tensor:
        """[N] discriminator logit of (scene state, action [N, 2] agent frame, m); > 0:
        looks expert."""
        from lasil_pyg.models.egat import scene_edge_inputs, scene_node_inputs

        if self.discriminator is None:
            raise RuntimeError(f"variant {self.variant!r} has no discriminator")
        x = torch.cat([scene_node_inputs(data, None, self.layout), action / POS_SCALE_M], dim=1)
        return self.discriminator(x, data.edge_index,
                                  scene_edge_inputs(data.edge_attr)).squeeze(-1)

    def action_distribution(self, data) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The policy on a scene: ``loc`` [N, 2] and ``scale_tril`` [N, 2, 2] of the action
        (future step 1) and the full ``mean`` [N, F, 2] / ``scale_tril`` [N, F, 2, 2]."""
        mean, tril = self.policy(data)
        return mean[:, 0], tril[:, 0], mean, tril

    def expert_view(self, batch: Batch, generator: torch.Generator | None = None) -> Batch:
        """Expert scenes in perturbed frames (the simulator's noise), as the learner sees."""
        from lasil_pyg.scene import reframe

        std = float(self.hparams.origin_noise_std)
        return reframe(batch, std, generator) if std > 0 else batch

    # ------------------------------------------------------------------- losses
    def _minibatch_generator(self) -> torch.Generator:
        seed = (int(self.hparams.seed) * 1_000_003 + int(self.global_rank)) * 1_000_003
        return torch.Generator().manual_seed((seed + int(self.global_step)) % (2**63 - 1))

    def compute_losses(self, expert: Batch, learner: Batch | None) -> dict[str, Tensor]:
        """Every loss term of one update (see the module docstring).

        ``expert``: a batch of expert scenes (the DataModule's); ``learner``: a minibatch of
        :class:`RolloutBuffer` scenes (None before the first collection: then only the BC
        and discriminator terms that need no learner data are computed).
        """
        from tensordict import TensorDict

        from lasil_pyg.models.policy import GaussianPolicy

        out: dict[str, Tensor] = {}
        loss = torch.zeros((), device=self.device)
        if learner is not None and learner.num_nodes > 0:
            loc, tril, _, _ = self.action_distribution(learner)
            n = loc.shape[0]
            td = TensorDict({
                "loc": loc, "scale_tril": tril, "value": self.value(learner).unsqueeze(-1),
                "action": learner.action, "action_log_prob": learner.log_prob,
                "advantage": learner.advantage.unsqueeze(-1),
                "value_target": learner.value_target.unsqueeze(-1),
            }, batch_size=[n])
            ppo = self.ppo_loss(td)
            # loss_objective + loss_critic + loss_entropy (a zero coefficient drops its key)
            loss = loss + sum(ppo[k] for k in ppo.keys() if k.startswith("loss_"))
            for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx",
                      "clip_fraction", "explained_variance"):
                if k in ppo.keys():
                    out[f"ppo/{k}"] = ppo[k].detach().float().mean()
        view = None
        if self.bc_weight > 0 or self.discriminator is not None:
            g = self._minibatch_generator()
            view = self.expert_view(expert, g)
        if self.bc_weight > 0:
            mean, tril = self.policy(view)
            nll = GaussianPolicy.nll(mean, tril, view.future, view.future_mask)
            loss = loss + self.bc_weight * nll
            out["bc_nll"] = nll.detach()
        if self.discriminator is not None and learner is not None:
            ok = view.future_mask[:, 0]
            e_logit = self.discriminator_logit(view, view.future[:, 0])[ok]
            l_logit = self.discriminator_logit(learner, learner.action)
            d_loss, acc = discriminator_loss(e_logit, l_logit)
            loss = loss + d_loss
            out["disc/loss"] = d_loss.detach()
            out.update({f"disc/{k}": v for k, v in acc.items()})
        out["loss"] = loss
        return out

    def training_step(self, batch: Batch, batch_idx: int) -> Tensor:
        learner = None
        if len(self.rollouts):
            learner = self.rollouts.sample(int(self.hparams.minibatch_scenes),
                                           self._minibatch_generator()).to(self.device)
        losses = self.compute_losses(batch, learner)
        n = int(learner.num_nodes) if learner is not None else int(batch.num_nodes)
        self.log_dict({f"train/{k}": v for k, v in losses.items() if k != "loss"},
                      batch_size=max(n, 1))
        self.log("train/loss", losses["loss"].detach(), batch_size=max(n, 1), prog_bar=True)
        return losses["loss"]

    def _eval_step(self, batch: Batch, batch_idx: int, prefix: str) -> Tensor:
        # the policy's expert NLL in perturbed frames (fixed noise per batch): comparable with
        # LASILModule's val/policy_nll, and what ModelCheckpoint monitors
        from lasil_pyg.models.policy import GaussianPolicy

        g = torch.Generator(device=batch.past.device).manual_seed(10_007 + int(batch_idx))
        view = self.expert_view(batch, g)
        mean, tril = self.policy(view)
        nll = GaussianPolicy.nll(mean, tril, view.future, view.future_mask)
        self.log(f"{prefix}/policy_nll", nll, batch_size=int(batch.num_nodes), sync_dist=True)
        return nll

    def validation_step(self, batch: Batch, batch_idx: int) -> Tensor:
        return self._eval_step(batch, batch_idx, "val")

    def test_step(self, batch: Batch, batch_idx: int) -> Tensor:
        return self._eval_step(batch, batch_idx, "test")

    def configure_optimizers(self):
        groups = [{"params": list(self.policy.parameters()) + list(self.critic.parameters()),
                   "lr": float(self.hparams.lr)}]
        if self.discriminator is not None:
            groups.append({"params": list(self.discriminator.parameters()),
                           "lr": float(self.hparams.disc_lr)})
        return torch.optim.Adam(groups)

    # -------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["lasil_pyg"] = {"module": "rl", "variant": self.variant,
                                   "class_path": f"{type(self).__module__}."
                                                 f"{type(self).__qualname__}",
                                   "model_format": RL_MODEL_FORMAT,
                                   "feature_layout": self.layout.to_dict()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        from lasil_pyg.model_meta import check_checkpoint_meta

        check_checkpoint_meta(checkpoint, module="rl", variant=self.variant,
                              model_format=RL_MODEL_FORMAT, layout=self.layout,
                              hparams=self.hparams, shape_keys=_SHAPE_KEYS)
