"""On-policy buffer: the scene graphs of the latest episodes, each node one transition.

Every stored scene is a :class:`torch_geometric.data.Data` of the agents that acted at one
step, with the per-node attributes the PPO update needs (``N`` nodes):

=============== ======= ===========================================================
name            shape   meaning
=============== ======= ===========================================================
action          [N, 2]  executed action: the sampled next position, agent frame (m)
log_prob        [N]     its log-density under the policy that sampled it
advantage       [N]     GAE advantage (:func:`lasil_pyg.rl.advantages.agent_gae`)
value_target    [N]     the critic's regression target (advantage + value)
value           [N]     the critic's value at collection time
=============== ======= ===========================================================

The buffer is replaced, not appended to, at every collection (PPO is on-policy).
"""

from __future__ import annotations

import torch
from torch_geometric.data import Batch, Data

TRANSITION_KEYS = ("action", "log_prob", "advantage", "value_target", "value")


class RolloutBuffer:
    """The scenes of the latest collection and minibatch sampling over them."""

    def __init__(self) -> None:
        self.scenes: list[Data] = []
        self.n_fills = 0

    def __len__(self) -> int:
        return len(self.scenes)

    @property
    def n_transitions(self) -> int:
        return int(sum(s.num_nodes for s in self.scenes))

    def replace(self, scenes: list[Data]) -> None:
        """Hold ``scenes`` (each with :data:`TRANSITION_KEYS`) instead of the old ones."""
        for i, s in enumerate(scenes):
            missing = [k for k in TRANSITION_KEYS if getattr(s, k, None) is None]
            if missing:
                raise ValueError(f"RolloutBuffer.replace: scene {i} lacks {missing}")
        self.scenes = [s for s in scenes if s.num_nodes > 0]
        self.n_fills += 1

    def sample(self, n_scenes: int, generator: torch.Generator | None = None) -> Batch:
        """A batch of ``n_scenes`` scenes drawn without replacement (all when fewer)."""
        if not self.scenes:
            raise RuntimeError("RolloutBuffer.sample: the buffer is empty (no episode "
                               "collected yet)")
        k = min(int(n_scenes), len(self.scenes))
        idx = torch.randperm(len(self.scenes), generator=generator)[:k].tolist()
        return Batch.from_data_list([self.scenes[i] for i in idx])
