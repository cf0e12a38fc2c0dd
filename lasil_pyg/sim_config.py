"""Simulator options, :class:`SimConfig` (re-exported by :mod:`lasil_pyg.sim.simulator`).

A small module of its own, importing nothing of the package, so that the training module
(:mod:`lasil_pyg.models.lasil_module`, which carries the run's post-processing switches as
``sim_cfg``) can hold one without importing the simulator (see docs/architecture.md,
"Layers").
"""

from __future__ import annotations

from dataclasses import dataclass

PROJECTIONS = ("route", "road")
"""Projection modes of :mod:`lasil_pyg.sim.postprocess` (``SimConfig.projection``)."""


@dataclass
class SimConfig:
    """Simulator options (the post-processing switches are the paper's ablations).

    Attributes:
        project: project planned positions onto the road (the "w/o On-road Projection"
            ablation switches it off).
        projection: ``'route'`` (the vehicle's own route corridor, default) or ``'road'``
            (nearest point of any lane or junction; needs a surface), see
            :mod:`lasil_pyg.sim.postprocess`.
        corridor_ahead_m / corridor_back_m: extent of the route corridor ahead of / behind
            the vehicle's route progress (m); planned points beyond it are clamped to its ends.
        corridor_spacing_m: spacing of the corridor's centre-line points (m).
        lqr: smooth plans with the LQR (see :mod:`lasil_pyg.sim.lqr`).
        sample: sample one future per vehicle (False: take the policy's mean).
        goal_threshold: exit distance to the final recorded position (m).
        lqr_eta: LQR control weight ``eta_a``.
        lqr_discretisation: ``'paper'`` (default, see :mod:`lasil_pyg.sim.lqr`) or ``'exact'``.
        n_plan: planned steps used by the LQR (the policy's future length).
        stuck_speed: a vehicle slower than this (m/s) ...
        stuck_after_s: ... for this long is reported stuck.
        offroad_distance: a vehicle farther than this from the road (m) is off-road.
        seed: seed of the simulator's random generator.
        device: torch device of the state and the observation.
        record_scenes: keep a CPU copy of every step's scene (LASIL learner states).
        progress_window: at most this many route points ahead of the last progress are
            searched per step (see :meth:`Simulator._update_progress`).
        waypoint_spacing: metres between waypoints; None takes the scene config's
            ``waypoint_spacing`` (or 1 m when it has none).
        memory_every: sample the process memory every this many steps (0: never).
    """

    project: bool = True
    projection: str = "route"
    corridor_ahead_m: float = 100.0
    corridor_back_m: float = 10.0
    corridor_spacing_m: float = 2.0
    lqr: bool = True
    sample: bool = True
    goal_threshold: float = 10.0
    lqr_eta: float = 1.0
    lqr_discretisation: str = "paper"
    n_plan: int = 10
    stuck_speed: float = 0.1
    stuck_after_s: float = 60.0
    offroad_distance: float = 1.5
    seed: int = 0
    device: str = "cpu"
    record_scenes: bool = False
    progress_window: int = 20
    waypoint_spacing: float | None = None
    memory_every: int = 50

    def __post_init__(self) -> None:
        if self.projection not in PROJECTIONS:
            raise ValueError(f"SimConfig.projection must be one of {PROJECTIONS}, got "
                             f"{self.projection!r}")
        for name in ("corridor_ahead_m", "corridor_spacing_m"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(self, name)}")
        if not float(self.corridor_back_m) >= 0:
            raise ValueError(f"SimConfig.corridor_back_m must be >= 0, got "
                             f"{self.corridor_back_m}")
