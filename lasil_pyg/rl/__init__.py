"""Reinforcement-learning pieces of the paper's RL baselines (MARL, MARL+BC, PS-GAIL, RAIL).

Pure tensor code, no simulator and no Lightning: the reward terms (:mod:`.rewards`), the
per-agent advantage estimation over episodes with a changing agent set (:mod:`.advantages`,
TorchRL's GAE) and the on-policy buffer of scene graphs (:mod:`.buffer`). The training
module is :class:`lasil_pyg.models.rl_module.RLModule`; episodes are collected by
:class:`lasil_pyg.callbacks.OnPolicyRolloutCallback`.
"""

from lasil_pyg.rl.advantages import agent_gae
from lasil_pyg.rl.buffer import RolloutBuffer
from lasil_pyg.rl.rewards import (
    RewardWeights,
    discriminator_loss,
    displacement_reward,
    gail_reward,
    offroad_reward,
    terminal_reward,
)

__all__ = ["RewardWeights", "RolloutBuffer", "agent_gae", "discriminator_loss",
           "displacement_reward", "gail_reward", "offroad_reward", "terminal_reward"]
