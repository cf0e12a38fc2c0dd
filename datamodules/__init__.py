"""Lightning data (installed as ``lasil_pyg.datamodules``). See docs/architecture.md."""

from lasil_pyg.datamodules.pneuma import ExpertSceneDataset, PneumaDataModule
from lasil_pyg.datamodules.replay import LEARNER_KEYS, LearnerReplayBuffer

__all__ = ["PneumaDataModule", "ExpertSceneDataset", "LearnerReplayBuffer", "LEARNER_KEYS"]
