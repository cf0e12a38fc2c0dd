"""Controllers for the closed-loop simulator: the :class:`Policy` protocol and its policies.

A policy receives an :class:`Observation` of all active vehicles at one step and returns
``[N, F, 2]`` planned future positions in network coordinates (steps ``t+1 .. t+F``). The
simulator post-processes plans (projection onto the road, LQR smoothing) unless the
policy sets ``postprocess = False``, then moves every vehicle to its first planned position.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from lasil_pyg.constants import STEP_DT
from lasil_pyg.data.cache import PeriodData


@dataclass
class Observation:
    """What every active vehicle sees at one step (``N`` active vehicles, all on one device).

    Attributes:
        step: period step of the observation (time ``step * dt``).
        agents: [N] long, vehicle indices within the period.
        past_world: [N, P, 2] past positions in network coordinates, oldest first, last =
            current; entries where ``past_mask`` is False are zero.
        past_mask: [N, P] bool.
        vtype: [N] long, vehicle type codes.
        dest: [N, 2] destination (final recorded position) in network coordinates.
        waypoints: [N, W, 2] route points ahead in network coordinates.
        waypoint_width: [N, W] road width at those points (m).
        light: [N, 4] light state of the current edge (``LightSchedule.state`` columns).
        dt: step length (s).
        sample: whether stochastic policies should sample (else take their mean).
        generator: the simulator's seeded random generator (on the observation's device).
        speed: [N] current speed (m/s): the last displacement over ``dt`` where two past
            positions exist, else the recorded speed at entry (a freshly entered vehicle
            has no history but did have a speed); None if unknown.
        batch: [N] long, ascending: the replica of each agent when the simulator steps
            several independent replicas of an episode together
            (:meth:`~lasil_pyg.sim.simulator.Simulator.run_replicas`); None for one.
        generators: with ``batch``, one seeded generator per replica; a stochastic policy
            draws replica ``r``'s numbers from ``generators[r]`` (:meth:`groups`).
    """

    step: int
    agents: torch.Tensor
    past_world: torch.Tensor
    past_mask: torch.Tensor
    vtype: torch.Tensor
    dest: torch.Tensor
    waypoints: torch.Tensor
    waypoint_width: torch.Tensor
    light: torch.Tensor
    dt: float = STEP_DT
    sample: bool = True
    generator: torch.Generator | None = None
    speed: torch.Tensor | None = None
    batch: torch.Tensor | None = None
    generators: list | None = None
    _scene: Any = field(default=None, repr=False)
    _scene_cfg: Any = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return int(self.agents.shape[0])

    @property
    def device(self) -> torch.device:
        return self.past_world.device

    def groups(self) -> list[tuple[torch.Generator | None, int, int]]:
        """``(generator, lo, hi)`` per replica with agents here: rows ``lo:hi`` belong to
        the replica that draws from ``generator`` (one group for a one-replica episode)."""
        if self.batch is None:
            return [(self.generator, 0, self.n)]
        counts = torch.bincount(self.batch, minlength=len(self.generators)).tolist()
        out, lo = [], 0
        for gen, c in zip(self.generators, counts):
            if c:
                out.append((gen, lo, lo + c))
            lo += c
        return out

    @property
    def current(self) -> torch.Tensor:
        """[N, 2] current positions."""
        return self.past_world[:, -1]

    def scene(self, cfg) -> Any:
        """The scene graph ``Data`` of this observation (built once per ``cfg``, then cached).

        Built outside ``torch.inference_mode`` (even when the caller is inside it) so the
        tensors can later be used for training (the learner states of LASIL's replay buffer).
        """
        if self._scene is None or self._scene_cfg is not cfg:
            from lasil_pyg.scene import build_scene

            # inference_mode(False): normal tensors even when the caller runs the simulator
            # under torch.inference_mode (inference tensors cannot be saved for backward).
            with torch.inference_mode(False), torch.no_grad():
                self._scene = build_scene(
                    self.past_world, self.past_mask, self.vtype, self.dest, self.waypoints,
                    self.waypoint_width, self.light, cfg, agent=self.agents,
                    generator=self.generator if self.batch is None else self.groups(),
                    batch=self.batch)
            self._scene_cfg = cfg
        return self._scene

    @property
    def has_scene(self) -> bool:
        return self._scene is not None


@runtime_checkable
class Policy(Protocol):
    """A controller the simulator can drive.

    ``postprocess``: whether the simulator should project and LQR-smooth the plans.
    ``plan(obs) -> [N, F, 2]`` future world positions for steps ``obs.step + 1 ..``.

    Optional: ``scene_cfg`` (the simulator then builds ``obs.scene(scene_cfg)`` itself, so
    the scene stage is timed separately), and ``finished(agents, step) -> [N] bool``, which,
    when present, replaces the simulator's goal/end-of-route exit rules for this policy.
    """

    postprocess: bool

    def plan(self, obs: Observation) -> torch.Tensor: ...


def _draw_groups(obs: Observation, n: int,
                generator: torch.Generator | None = None) -> list[tuple]:
    """``(generator, lo, hi)``: which generator draws the plans of agents ``lo:hi`` of the
    ``n``: ``generator`` when given (else the observation's) for all of them, or, with
    replicas, each replica's own (:meth:`Observation.groups`), so a replica draws what it
    would draw alone."""
    if generator is not None or obs.batch is None:
        return [(generator if generator is not None else obs.generator, 0, n)]
    return obs.groups()


def _joined(parts: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat(parts) if len(parts) != 1 else parts[0]


def sample_plans(net_cls, mean: torch.Tensor, scale_tril: torch.Tensor, obs: Observation,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """One sampled future per agent, [N, F, 2], from ``net_cls.sample`` (the network class's
    Gaussian sampler), drawn as :func:`_draw_groups` says."""
    return _joined([net_cls.sample(mean[lo:hi], scale_tril[lo:hi], 1, g)[0]
                    for g, lo, hi in _draw_groups(obs, mean.shape[0], generator)])


def plan_noise(obs: Observation, n: int, n_future: int,
               generator: torch.Generator | None = None, device: torch.device | str = "cpu",
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[N, F, 2] standard-normal noise of one plan per agent, the numbers
    :func:`sample_plans` draws through ``GaussianPolicy.sample`` (one ``randn`` of
    ``[1, n, F, 2]`` in the plan's dtype per :func:`_draw_groups` entry)."""
    return _joined([torch.randn((1, hi - lo, n_future, 2), generator=g, device=device,
                                dtype=dtype)[0]
                    for g, lo, hi in _draw_groups(obs, n, generator)])


class LearnedPolicy:
    """A trained :class:`~lasil_pyg.models.policy.GaussianPolicy` as a simulator controller.

    Args:
        policy: the network; ``forward(data) -> (mean [N, F, 2], scale_tril [N, F, 2, 2])``
            in each agent's frame. One whose ``world_plan_applies()`` is True
            (:class:`~lasil_pyg.models.policy.GaussianPolicy`) plans through its
            ``world_plan(data, noise) -> [N, F, 2]`` world positions, from
            :func:`plan_noise` (the same plan, fewer ops).
        scene_cfg: the ``SceneConfig`` the policy was trained with.
        sample: sample one future per vehicle (True) or take the mean (False); None
            follows the simulator's ``SimConfig.sample``.
        generator: random generator for sampling; None uses the simulator's.
        device: where the network runs (the observation is moved there).
    """

    postprocess = True

    def __init__(self, policy: torch.nn.Module, scene_cfg, sample: bool | None = None,
                 generator: torch.Generator | None = None, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        self.scene_cfg = scene_cfg
        self.sample = sample
        self.generator = generator

    def plan(self, obs: Observation) -> torch.Tensor:
        from lasil_pyg.scene import frame_to_world

        data = obs.scene(self.scene_cfg)
        data_dev = data.to(self.device) if obs.device != self.device else data
        sample = obs.sample if self.sample is None else self.sample
        with torch.inference_mode():
            if getattr(self.policy, "world_plan_applies", lambda: False)():  # its own plan
                noise = (plan_noise(obs, data_dev.num_nodes, self.policy.layout.n_future,
                                    self.generator, self.device, data_dev.past.dtype)
                         if sample else None)
                world = self.policy.world_plan(data_dev, noise)
            else:
                mean, scale_tril = self.policy(data_dev)
                xy = (sample_plans(type(self.policy), mean, scale_tril, obs, self.generator)
                      if sample else mean)
                world = frame_to_world(xy, data_dev.origin, data_dev.heading)
        # Leave inference mode: the simulator writes the result into its state.
        return world.clone().to(obs.device)


class LogReplayPolicy:
    """Moves every vehicle along its recorded trajectory (the log as a policy).

    The plan is the recorded positions at ``step + 1 .. step + F``; after a vehicle's
    record ends it holds its last recorded position. ``finished`` ends a vehicle exactly at
    its last recorded step, so a replay rollout reproduces the log (positions and activity)
    exactly, and every metric against the log is zero.
    """

    postprocess = False

    def __init__(self, period: PeriodData, n_steps: int = 10):
        self.period = period
        self.n_steps = int(n_steps)
        self._dev: dict[torch.device, dict[str, torch.Tensor]] = {}

    def _arrays(self, device: torch.device) -> dict[str, torch.Tensor]:
        if device not in self._dev:
            p = self.period
            self._dev[device] = {
                "pos": torch.as_tensor(np.asarray(p.pos, dtype=np.float32), device=device),
                "offset": torch.as_tensor(np.asarray(p.offset, dtype=np.int64), device=device),
                "first": torch.as_tensor(np.asarray(p.first_step, dtype=np.int64),
                                         device=device),
                "n": torch.as_tensor(np.asarray(p.n_steps, dtype=np.int64), device=device),
            }
        return self._dev[device]

    def plan(self, obs: Observation) -> torch.Tensor:
        a = self._arrays(obs.device)
        k = torch.arange(1, self.n_steps + 1, device=obs.device)
        rel = obs.step + k[None, :] - a["first"][obs.agents, None]
        rel = torch.minimum(rel.clamp_min(0), a["n"][obs.agents, None] - 1)
        return a["pos"][a["offset"][obs.agents, None] + rel]

    def finished(self, agents: torch.Tensor, step: int) -> torch.Tensor:
        a = self._arrays(agents.device)
        return step >= a["first"][agents] + a["n"][agents] - 1


class ConstantVelocityPolicy:
    """Extrapolates each vehicle's last observed velocity.

    A vehicle with a single observed position (just entered) moves at ``obs.speed``
    along its route's direction (or holds when the speed is unknown).
    """

    postprocess = True

    def __init__(self, n_steps: int = 10, dt: float = STEP_DT):
        self.n_steps = int(n_steps)
        self.dt = float(dt)

    def plan(self, obs: Observation) -> torch.Tensor:
        cur = obs.past_world[:, -1]
        has_prev = obs.past_mask[:, -2:].all(dim=1, keepdim=True)
        fallback = torch.zeros_like(cur)
        if obs.speed is not None:
            # along the route (tangent between the first two waypoints), else to the goal
            ahead = obs.waypoints[:, 1] - obs.waypoints[:, 0]
            to_goal = obs.dest - cur
            ahead = torch.where(ahead.norm(dim=1, keepdim=True) > 1e-3, ahead, to_goal)
            unit = ahead / ahead.norm(dim=1, keepdim=True).clamp_min(1e-6)
            fallback = unit * (obs.speed * obs.dt)[:, None]
        disp = torch.where(has_prev, cur - obs.past_world[:, -2], fallback)
        k = torch.arange(1, self.n_steps + 1, device=cur.device, dtype=cur.dtype)
        return cur[:, None, :] + k[None, :, None] * disp[:, None, :]
