"""Re-export of :mod:`lasil_pyg.replay` (the learner replay buffer), its former home.

The buffer lives outside the data modules so that the training module
(:mod:`lasil_pyg.models.lasil_module`) can hold one without importing
``lasil_pyg.datamodules`` (see docs/architecture.md, "Layers").
"""

from lasil_pyg.replay import LEARNER_KEYS, LearnerReplayBuffer

__all__ = ["LEARNER_KEYS", "LearnerReplayBuffer"]
