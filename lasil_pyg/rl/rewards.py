"""Reward terms of the RL baselines and the GAIL discriminator's loss.

Per agent ``i`` that acts at step ``t`` (its action moves it from ``p_t`` to ``p_{t+1}``),
the reward of that transition is the weighted sum of (paper supplement, weights of
:class:`RewardWeights`):

- displacement: ``-w_d * ||p_{t+1} - q_{t+1}||`` with ``q`` the agent's recorded position
  at the same period step (its last recorded one once the recording has ended), in m.
  Summed over an episode this is ``-w_d * T *`` the average distance between the simulated
  and the recorded trajectory, the paper's "average distance as a penalty";
- off-road: ``-w_o`` when ``p_{t+1}`` is farther than ``SimConfig.offroad_distance`` from
  every road's surface;
- terminal: ``+w_T`` once, on the transition after which the agent is removed because it
  reached its goal (the supplement names the term without defining it further; this is the
  definition used here, stated in docs/architecture.md);
- GAIL: ``-log(1 - D(s, a)) = softplus(logit)``, the discriminator's belief that the pair
  is expert (PS-GAIL and RAIL only).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (0 switches a term off).

    The paper's MARL reward: displacement 0.01, off-road 1, terminal 0.01, no GAIL term;
    PS-GAIL: only the GAIL term; RAIL: both.
    """

    displacement: float = 0.01
    offroad: float = 1.0
    terminal: float = 0.01
    gail: float = 0.0

    def __post_init__(self) -> None:
        for name in ("displacement", "offroad", "terminal", "gail"):
            v = float(getattr(self, name))
            if not v >= 0.0:
                raise ValueError(f"RewardWeights.{name} must be >= 0, got {v}")

    @property
    def uses_discriminator(self) -> bool:
        return self.gail > 0


def displacement_reward(position: Tensor, recorded: Tensor, weight: float) -> Tensor:
    """[N] ``-weight * ||position - recorded||`` (both [N, 2], m)."""
    return -float(weight) * (position - recorded).norm(dim=-1)


def offroad_reward(offroad: Tensor, weight: float) -> Tensor:
    """[N] ``-weight`` where ``offroad`` [N] bool, else 0."""
    return -float(weight) * offroad.to(torch.float32)


def terminal_reward(reached_goal: Tensor, weight: float) -> Tensor:
    """[N] ``+weight`` on the transition after which the agent leaves at its goal."""
    return float(weight) * reached_goal.to(torch.float32)


def gail_reward(logit: Tensor) -> Tensor:
    """[N] ``-log(1 - sigmoid(logit))`` = ``softplus(logit)``, logit = discriminator output
    (positive: looks expert). Non-negative, so it never rewards leaving early."""
    return F.softplus(logit)


def discriminator_loss(expert_logit: Tensor, learner_logit: Tensor) -> tuple[Tensor, dict]:
    """Binary cross-entropy of the GAIL discriminator: expert pairs labelled 1, learner 0.

    Each side is averaged on its own and the two means are added (so the two sides weigh
    the same whatever their sizes; an empty side contributes 0).

    Returns:
        the loss and detached diagnostics: ``acc_expert`` (share of expert logits > 0),
        ``acc_learner`` (share of learner logits < 0), ``accuracy`` (their mean).
    """
    def side(logit: Tensor, label: float) -> Tensor:
        if logit.numel() == 0:
            return logit.sum() * 0.0
        return F.binary_cross_entropy_with_logits(logit, torch.full_like(logit, label))

    loss = side(expert_logit, 1.0) + side(learner_logit, 0.0)
    with torch.no_grad():
        acc_e = (expert_logit > 0).float().mean() if expert_logit.numel() else torch.tensor(0.)
        acc_l = (learner_logit < 0).float().mean() if learner_logit.numel() else torch.tensor(0.)
    return loss, {"acc_expert": acc_e, "acc_learner": acc_l, "accuracy": 0.5 * (acc_e + acc_l)}
