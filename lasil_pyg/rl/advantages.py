"""Advantages of agents that enter and leave during an episode (TorchRL's GAE).

Episode quantities are laid out per window vehicle and step, ``[V, T]``: row ``v`` is one
vehicle, column ``t`` the transition from episode step ``t`` to ``t + 1``. A vehicle acts on
one contiguous run of steps (it enters once and exits once); outside that run its cells are
padding (``acted`` False). The value after the last transition of the run is:

- 0 when the vehicle was removed (goal or end of route): ``terminated``;
- the critic's value of its state at ``t + 1`` when the episode was cut there (truncation):
  the collector observes every vehicle still active one step past the last action for
  exactly this bootstrap.

Padding cells get reward 0, value 0 and ``done``, so no return flows across them.
"""

from __future__ import annotations

import torch
from torch import Tensor


def agent_gae(reward: Tensor, value: Tensor, next_value: Tensor, acted: Tensor,
              terminated: Tensor, gamma: float = 0.99, lmbda: float = 0.95
              ) -> tuple[Tensor, Tensor]:
    """GAE advantages and value targets of a ``[V, T]`` episode grid.

    Args:
        reward: [V, T] reward of each transition.
        value: [V, T] critic value of the state the transition starts from.
        next_value: [V, T] critic value of the state it ends in (ignored where
            ``terminated``; the bootstrap value at a truncation).
        acted: [V, T] bool, the vehicle acted at step t (False: padding).
        terminated: [V, T] bool, the vehicle was removed after this transition.
        gamma, lmbda: discount and GAE lambda.

    Returns:
        advantage [V, T] and value target (``advantage + value``) [V, T]; 0 on padding.
    """
    # imported here: only the RL baselines need TorchRL, and importing it costs ~1 s that
    # every LASIL command (which imports the callbacks package) would otherwise pay
    from torchrl.objectives.value.functional import generalized_advantage_estimate

    acted = acted.bool()
    if reward.shape != value.shape or reward.shape != acted.shape or reward.dim() != 2:
        raise ValueError(f"agent_gae: reward {tuple(reward.shape)}, value "
                         f"{tuple(value.shape)} and acted {tuple(acted.shape)} must be one "
                         "[V, T] shape")
    if reward.numel() == 0:
        return torch.zeros_like(reward), torch.zeros_like(reward)
    zero = torch.zeros_like(reward)
    r = torch.where(acted, reward, zero)
    v = torch.where(acted, value, zero)
    term = terminated.bool() & acted
    nv = torch.where(acted & ~term, next_value, zero)
    # the run ends where the next cell is padding (exit or truncation) or the episode ends
    nxt_acted = torch.cat([acted[:, 1:], torch.zeros_like(acted[:, :1])], dim=1)
    done = ~acted | term | ~nxt_acted
    adv, target = generalized_advantage_estimate(
        gamma, lmbda, v.unsqueeze(-1), nv.unsqueeze(-1), r.unsqueeze(-1), done.unsqueeze(-1),
        (~acted | term).unsqueeze(-1), time_dim=-2)
    adv, target = adv.squeeze(-1), target.squeeze(-1)
    return torch.where(acted, adv, zero), torch.where(acted, target, zero)
