"""Learner replay buffer: scenes visited by the current policy in closed loop.

:class:`~lasil_pyg.callbacks.LearnerRolloutCallback` empties and refills the buffer every
``N`` training steps; :class:`~lasil_pyg.models.lasil_module.LASILModule` samples batches
of learner scenes from it for the learner term of the VAE loss,
``L_VAE = L(expert s_p | s_c) + lambda * L(learner s_p | s_c)``. It lives outside the data
modules (re-exported by :mod:`lasil_pyg.datamodules.replay`) so that the training module
imports no ``lasil_pyg.datamodules`` (docs/architecture.md, "Layers").

Learner scenes need ``past``, ``past_mask``, ``ctx``, ``edge_index``, ``edge_attr``
(no ``future``). They are kept on the CPU so the buffer costs no accelerator memory and
travels in checkpoints (:meth:`state_dict`), which makes a resumed run train on exactly the
buffer it was killed with.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch_geometric.data import Batch, Data

LEARNER_KEYS: tuple[str, ...] = ("past", "past_mask", "ctx", "edge_index", "edge_attr")
"""Scene attributes a learner scene must carry (see :mod:`lasil_pyg.features`)."""

# Optional attributes kept when present (useful for figures and debugging, cheap).
_OPTIONAL_KEYS: tuple[str, ...] = ("origin", "heading", "agent", "vtype")


class LearnerReplayBuffer:
    """A bounded FIFO of learner scene graphs (CPU :class:`~torch_geometric.data.Data`).

    Args:
        capacity: maximum number of scenes kept; adding more drops the oldest.
    """

    def __init__(self, capacity: int = 1000):
        if capacity < 1:
            raise ValueError(f"LearnerReplayBuffer: capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._scenes: list[Data] = []
        self.n_fills = 0  # number of clear-and-refill cycles (for logging and resume checks)

    def __len__(self) -> int:
        return len(self._scenes)

    @property
    def n_agents(self) -> int:
        """Total number of agents (nodes) over the stored scenes."""
        return sum(int(s.num_nodes) for s in self._scenes)

    def clear(self) -> None:
        self._scenes.clear()

    def add(self, scenes: Iterable[Data]) -> int:
        """Store ``scenes`` (moved to the CPU, reduced to the learner keys); returns how many.

        Scenes without agents are skipped. Raises ``KeyError`` naming the missing attribute
        when a scene lacks one of :data:`LEARNER_KEYS`.
        """
        added = 0
        for scene in scenes:
            if scene.num_nodes is None or int(scene.num_nodes) == 0:
                continue
            missing = [k for k in LEARNER_KEYS if getattr(scene, k, None) is None]
            if missing:
                raise KeyError(f"LearnerReplayBuffer.add: learner scene lacks {missing}")
            kept = {k: scene[k].detach().cpu() for k in LEARNER_KEYS}
            for k in _OPTIONAL_KEYS:
                v = getattr(scene, k, None)
                if isinstance(v, torch.Tensor):
                    kept[k] = v.detach().cpu()
            self._scenes.append(Data(**kept, num_nodes=int(scene.num_nodes)))
            added += 1
        if len(self._scenes) > self.capacity:
            del self._scenes[: len(self._scenes) - self.capacity]
        return added

    def refill(self, scenes: Iterable[Data]) -> int:
        """Empty the buffer, then :meth:`add` ``scenes``."""
        self.clear()
        self.n_fills += 1
        return self.add(scenes)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """Draw ``batch_size`` scenes uniformly (with replacement when the buffer is smaller).

        Returns a :class:`~torch_geometric.data.Batch` on the CPU. Raises ``RuntimeError`` when
        the buffer is empty.
        """
        if not self._scenes:
            raise RuntimeError("LearnerReplayBuffer.sample: the buffer is empty "
                               "(is LearnerRolloutCallback in the trainer's callbacks?)")
        n = len(self._scenes)
        if batch_size <= n:
            idx = torch.randperm(n, generator=generator)[:batch_size]
        else:
            idx = torch.randint(n, (batch_size,), generator=generator)
        return Batch.from_data_list([self._scenes[int(i)] for i in idx])

    # --------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict:
        return {"capacity": self.capacity, "n_fills": self.n_fills,
                "scenes": [s.to_dict() for s in self._scenes]}

    def load_state_dict(self, state: dict) -> None:
        self.capacity = int(state["capacity"])
        self.n_fills = int(state.get("n_fills", 0))
        self._scenes = [Data.from_dict(d) for d in state["scenes"]]
