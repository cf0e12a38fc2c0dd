"""Training callbacks (installed as ``lasil_pyg.callbacks``). See docs/architecture.md."""

from lasil_pyg.callbacks.animation import RolloutAnimationCallback
from lasil_pyg.callbacks.figures import TrajectoryFigureCallback
from lasil_pyg.callbacks.rl_rollout import OnPolicyRolloutCallback, collect_episode
from lasil_pyg.callbacks.rollout import LearnerRolloutCallback, learner_rollout
from lasil_pyg.callbacks.validation import ClosedLoopValidationCallback

__all__ = ["LearnerRolloutCallback", "ClosedLoopValidationCallback", "TrajectoryFigureCallback",
           "RolloutAnimationCallback", "learner_rollout", "OnPolicyRolloutCallback",
           "collect_episode"]
