"""Closed-loop simulator: :class:`Simulator`, the :class:`Policy` protocol and policies,
the LQR smoother and exports (see docs/architecture.md and :mod:`lasil_pyg.sim.simulator`).
"""

from lasil_pyg.sim.lqr import LQRSmoother
from lasil_pyg.sim.policies import (
    ConstantVelocityPolicy,
    LearnedPolicy,
    LogReplayPolicy,
    Observation,
    Policy,
)
from lasil_pyg.sim.simulator import REASONS, Rollout, SimConfig, Simulator

__all__ = [
    "ConstantVelocityPolicy",
    "LQRSmoother",
    "LearnedPolicy",
    "LogReplayPolicy",
    "Observation",
    "Policy",
    "REASONS",
    "Rollout",
    "SimConfig",
    "Simulator",
]
