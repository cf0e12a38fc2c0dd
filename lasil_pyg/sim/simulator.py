"""The closed-loop multi-agent simulator.

State (``V_w`` = vehicles of the period that are active at some step of the window, all
kept as device tensors): position history ``[V_w, P, 2]`` with mask, route progress
(index into each vehicle's own 1 m route polyline), type, destination, life-cycle flags.
One :meth:`Simulator.run` step at period step ``s``, for all active vehicles at once:

1. entries: vehicles whose first recorded step is ``s`` become active at their first
   recorded position (history masked before it); vehicles already recorded at the start
   step start from their recorded state with their recorded history;
2. the state at ``s`` is recorded into the :class:`Rollout`;
3. exits: a vehicle is removed (and the reason logged) when it is within
   ``goal_threshold`` of its final recorded position (``'goal'``) or has run out of route
   (``'end_of_route'``: its route progress is at the route's last point *and* it is past
   that point along the route's final direction, i.e. it drove off the end of its route
   without meeting its goal). A policy with a ``finished(agents, step)`` method (the log
   replay) decides exits itself (``'end_of_log'``). Vehicles never disappear otherwise;
4. observation gather (history, waypoints ahead of the route progress, light state of the
   current edge: the gathers of :mod:`lasil_pyg.scene.gathers`, the ones expert scenes use)
   -> scene graph -> policy (``torch.inference_mode``) -> one sampled (or mean) future per
   vehicle;
5. NaN/inf guard: a plan with a non-finite value is replaced by holding the current
   position, counted in ``counters['nan_guard']``;
6. post-processing (policies with ``postprocess``: :class:`~lasil_pyg.sim.postprocess.
   PlanPostprocessor`, shared with the trajectory figure):
   projection of every planned position into the vehicle's own route corridor (default,
   ``SimConfig.projection = 'route'``) or onto the nearest point of any road (``'road'``),
   then LQR smoothing from the current position and velocity;
7. every vehicle moves to its first planned position; progress (the cache's rule,
   :meth:`~lasil_pyg.scene.gathers.RouteArrays.advance`), stuck and off-road bookkeeping.

No per-vehicle Python loop runs inside a step.

**Replicas.** :meth:`Simulator.run_replicas` (and ``reset(..., seeds=[...])``) runs one
independent copy of the episode per seed in this one state: the window's vehicles are tiled
once per replica, each step builds ONE scene graph of all replicas (no edge between two
replicas), runs the policy, the projection and the LQR once, and each replica draws its
random numbers from its own generator in the order a one-replica run of its seed does. This
is how the evaluation runs its ``n_rollouts`` rollouts of a scene.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from lasil_pyg.data.cache import PeriodData
from lasil_pyg.roads.surface import RoadSurface
from lasil_pyg.scene.gathers import (
    LightArrays,
    RouteArrays,
    as_tensor,
    period_tensors,
    waypoint_stride,
)
from lasil_pyg.scene.graph import neighbour_search_clock
from lasil_pyg.scene.kernel import norm2_rounding, scene_kernel
from lasil_pyg.scene.layout import SceneConfig
from lasil_pyg.sim.policies import Observation, Policy
from lasil_pyg.sim.postprocess import PlanPostprocessor
from lasil_pyg.sim_config import SimConfig

LIGHT_TABLE_BUDGET_MB = 64.0
"""Upper bound on a run's precomputed light states (:meth:`Simulator._light_table`); a
longer run or a larger network computes them step by step instead."""
REASONS = ("not_removed", "goal", "end_of_route", "end_of_log")
"""Removal reason codes: ``Rollout.removal_code`` indexes this tuple."""
STAGES = ("scene", "neighbours", "policy", "projection", "lqr", "bookkeeping")
COUNTERS = ("entries", "initial", "nan_guard", "stuck", "offroad", "agent_steps")
"""Event counts of a rollout (``Rollout.counters``), per replica."""


@dataclass
class Rollout:
    """Result of :meth:`Simulator.run` (``T`` recorded steps, ``V_w`` window vehicles).

    ``pos[k]`` is the state at period step ``steps[k] = start_step + k``; ``T = n_steps + 1``
    (the initial state plus one state per simulated step).
    """

    start_step: int
    steps: np.ndarray  # [T] int64
    agents: np.ndarray  # [V_w] int64 period vehicle indices
    pos: np.ndarray  # [T, V_w, 2] float32, NaN where not active
    active: np.ndarray  # [T, V_w] bool
    removal_step: np.ndarray  # [V_w] int64, last active step of removed vehicles, -1 otherwise
    removal_code: np.ndarray  # [V_w] int8 into REASONS
    entry_step: np.ndarray  # [V_w] int64, first active step in the window
    stuck: np.ndarray  # [V_w] bool, was stuck at some step
    offroad: np.ndarray  # [V_w] bool, was off-road at some step
    counters: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    """Wall seconds per stage (:data:`STAGES`)."""
    cpu_timings: dict = field(default_factory=dict)
    """The simulating thread's CPU seconds per stage."""
    memory_mb: list = field(default_factory=list)  # (step, resident MB) samples
    scenes: list = field(default_factory=list)
    dt: float = 0.4
    cross_track: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    """[agent-steps] distance (m) of every simulated position from its route point (the
    vehicle's route progress): how far vehicles stray from their own road."""

    def route_stats(self) -> dict[str, float]:
        """Cross-track error p50 / p90 (m) and the share of removed vehicles that reached
        their goal (the rest ran off the end of their route)."""
        ct = self.cross_track
        removed = self.removal_code > 0
        goal = self.removal_code == REASONS.index("goal")
        return {"cross_track_p50": float(np.percentile(ct, 50)) if len(ct) else math.nan,
                "cross_track_p90": float(np.percentile(ct, 90)) if len(ct) else math.nan,
                "reached_share": float(goal.sum() / removed.sum()) if removed.any()
                else math.nan}

    @property
    def removal_reason(self) -> list[str]:
        return [REASONS[c] for c in self.removal_code]

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    def recorded(self, period: PeriodData) -> np.ndarray:
        """[T, V_w, 2] float32 logged positions on the rollout grid (NaN where not recorded):
        :func:`lasil_pyg.metrics.recorded_grid` of the rollout's steps and agents."""
        from lasil_pyg.metrics import recorded_grid

        return recorded_grid(period, self.steps, self.agents, dtype=np.float32)

    def velocity(self, dt: float | None = None) -> np.ndarray:
        """[T, V_w, 2] backward-difference velocity (m/s); NaN at each vehicle's first step."""
        dt = self.dt if dt is None else dt
        v = np.full_like(self.pos, np.nan)
        v[1:] = (self.pos[1:] - self.pos[:-1]) / dt
        return v

    def summary(self) -> dict:
        reasons = {r: int((self.removal_code == i).sum()) for i, r in enumerate(REASONS)}
        return {
            "start_step": int(self.start_step), "n_steps": int(self.n_steps - 1),
            "vehicles": int(len(self.agents)), "removals": reasons,
            "counters": {k: int(v) for k, v in self.counters.items()},
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "stuck_vehicles": int(self.stuck.sum()), "offroad_vehicles": int(self.offroad.sum()),
            "memory_mb": self.memory_mb,
        }

    def save_npz(self, path: str | Path) -> None:
        np.savez_compressed(path, start_step=self.start_step, steps=self.steps,
                            agents=self.agents, pos=self.pos, active=self.active,
                            removal_step=self.removal_step, removal_code=self.removal_code,
                            entry_step=self.entry_step, stuck=self.stuck, offroad=self.offroad,
                            dt=self.dt)


@dataclass(frozen=True)
class Episode:
    """One closed-loop episode of :meth:`Simulator.run_episodes`: ``n_steps`` steps of
    ``period`` from its step ``start_step``, random numbers from ``seed``."""

    period: PeriodData
    start_step: int
    n_steps: int
    seed: int = 0


@dataclass
class SimState:
    """The simulator's state at one period step, as :meth:`Simulator.reset` /
    :meth:`Simulator.step` return it (``V_w`` window vehicles, ``N`` active ones; with R
    replicas every ``[V_w]`` below is ``[R * V_w]``, replica-major).

    Attributes:
        step: period step of this state.
        slots: [N] long window slots of the active vehicles (index ``Rollout.agents``).
        obs: their :class:`~lasil_pyg.sim.policies.Observation` (``obs.scene(cfg)`` gives the
            policy's scene graph); None when nobody is active or the episode is over.
        entered: [V_w] bool, became active at this step.
        exited: [V_w] bool, removed at this step (``Rollout.removal_code`` says why).
        done: the episode's ``n_steps`` are simulated.
        position: [V_w, 2] position of every window vehicle at this step (NaN for vehicles
            not yet entered or already removed before this step; a vehicle removed at this
            step keeps its last position).
        offroad: [V_w] bool, the vehicle's move into this step ended farther than
            ``SimConfig.offroad_distance`` from every road (None without a surface).
        info: counts of this step (active, entered, exited).
    """

    step: int
    slots: torch.Tensor
    obs: Observation | None
    entered: torch.Tensor
    exited: torch.Tensor
    done: bool
    position: torch.Tensor | None = None
    offroad: torch.Tensor | None = None
    info: dict = field(default_factory=dict)


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        import os

        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, AttributeError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _split_scenes(recorded: list, n_replicas: int) -> list[list]:
    """Per replica, the recorded ``(scene, replica of each node)`` pairs of a multi-replica
    episode cut into that replica's own scenes (no edge joins two replicas), skipping steps
    where the replica had nobody active, as its one-replica run records them."""
    out: list[list] = [[] for _ in range(n_replicas)]
    for scene, batch in recorded:
        for r in torch.unique(batch).tolist():
            out[r].append(scene.subgraph(batch == r))
    return out


class _Timer:
    """Accumulates wall time (``total``) and the thread's CPU time (``cpu``) per stage;
    synchronises CUDA so stages are attributed right. On a shared machine wall time includes
    waiting for a core; with one torch thread the CPU time is the stage's own cost."""

    def __init__(self, device: torch.device):
        self.sync = device.type == "cuda"
        self.total = dict.fromkeys(STAGES, 0.0)
        self.cpu = dict.fromkeys(STAGES, 0.0)
        self._t, self._c = time.perf_counter(), time.thread_time()

    def lap(self, stage: str) -> None:
        if self.sync:
            torch.cuda.synchronize()
        now, cnow = time.perf_counter(), time.thread_time()
        self.total[stage] += now - self._t
        self.cpu[stage] += cnow - self._c
        self._t, self._c = now, cnow

    def move(self, src: str, dst: str, wall: float, cpu: float) -> None:
        """Re-attribute time measured inside stage ``src`` to stage ``dst``."""
        self.total[src] -= wall
        self.total[dst] += wall
        self.cpu[src] -= cpu
        self.cpu[dst] += cpu


class Simulator:
    """Closed-loop rollout of ``policy`` on one recording period.

    Args:
        period: the recording period (vehicles, routes, lights).
        surface: drivable surface for projection and the off-road check; None disables both.
        policy: any :class:`~lasil_pyg.sim.policies.Policy`.
        cfg: :class:`SimConfig`.
        scene_cfg: ``SceneConfig`` for scene building (history length, waypoints and their
            spacing); default the policy's ``scene_cfg``, else ``SceneConfig()``.
    """

    def __init__(self, period: PeriodData, surface: RoadSurface | None, policy: Policy,
                 cfg: SimConfig | None = None, scene_cfg=None):
        self.period = period
        self.surface = surface
        self.policy = policy
        self.cfg = cfg or SimConfig()
        if scene_cfg is None:
            scene_cfg = getattr(policy, "scene_cfg", None)
        self.scene_cfg = scene_cfg if scene_cfg is not None else SceneConfig()
        self.device = torch.device(self.cfg.device)
        self.post = PlanPostprocessor(self.cfg, period.dt, surface)
        spacing = self.cfg.waypoint_spacing
        if spacing is None:
            spacing = float(self.scene_cfg.waypoint_spacing)
        self.wp_step = waypoint_stride(spacing, period.route_ds)
        self.n_past = int(self.scene_cfg.n_past)
        self.n_wp = int(self.scene_cfg.n_waypoints)
        self._period_lights = LightArrays.of(period.lights, self.device)
        self._lights = self._period_lights  # the episodes' schedules (reset_episodes)
        self._gens: list[torch.Generator] = []  # one per replica, seeded by reset()
        self._gen: torch.Generator | None = None

    # ----------------------------------------------------------------- helpers
    @property
    def lqr(self):
        """The LQR smoother of ``SimConfig.n_plan``-step plans (plans of another length get
        their own, :meth:`PlanPostprocessor.lqr`)."""
        return self.post.lqr(self.cfg.n_plan)

    def light_state(self, edge: torch.Tensor, t: float) -> torch.Tensor:
        """[N] edges at period time t -> [N, 4] float32 (:func:`lasil_pyg.scene.gathers.
        light_state`, as :meth:`LightSchedule.state`) of this simulator's period."""
        return self._period_lights.state(edge, t)

    def _window(self, period: PeriodData, start: int, n_steps: int) -> dict:
        """The vehicles of ``period`` active at some step of ``start .. start + n_steps``
        and their state at entry (CPU tensors, one row per vehicle)."""
        pt = period_tensors(period)
        end = start + n_steps
        last = period.first_step.astype(np.int64) + period.n_steps - 1
        veh = np.flatnonzero((period.first_step <= end) & (last >= start)).astype(np.int64)
        veh_t = as_tensor(veh)
        enter = torch.clamp_min(pt.first_step[veh_t], start)
        # Recorded history up to each vehicle's entry step (masked where not recorded).
        past, past_mask, _, _ = pt.window(veh_t, enter, self.n_past, 0)
        here = pt.table[:, 0].index_select(0, veh_t) + enter
        return {"veh": veh, "agents": veh_t, "enter": enter, "vtype": pt.vtype[veh_t],
                "dest": pt.destination(veh_t), "hist": past, "hist_mask": past_mask,
                "prog": pt.prog[here].long(), "entry_speed": pt.speed[here],
                "routes": pt.routes.select(veh_t)}

    def _setup(self, episodes: list[Episode]) -> None:
        """Gather the episodes' vehicles and their route arrays onto the device.

        Every per-vehicle state tensor holds the episodes one after the other (episode ``e``
        = slots ``_ep_slots[e]``; R replicas of one window: slot ``r * V_w + i`` = vehicle
        ``i`` in replica ``r``); the route arrays are stored once per distinct window
        (period, start, length) and addressed through ``self._row`` (slot -> route row)."""
        dev = self.device
        self._light_lookup = None  # the run's light table: reset_episodes builds it
        windows: dict[tuple, dict] = {}
        parts, route_parts, n_rows = [], [], 0
        for ep in episodes:
            key = (id(ep.period), int(ep.start_step), int(ep.n_steps))
            if key not in windows:
                w = self._window(ep.period, int(ep.start_step), int(ep.n_steps))
                w["row0"] = n_rows
                n_rows += len(w["veh"])
                route_parts.append(w["routes"])
                windows[key] = w
            parts.append(windows[key])

        def cat(name: str) -> torch.Tensor:
            if len(parts) == 1:
                return parts[0][name].to(dev)
            return torch.cat([w[name] for w in parts]).to(dev)

        self.agents = cat("agents")
        self.enter_step = cat("enter")
        self.vtype = cat("vtype")
        self.dest = cat("dest")
        self.hist = cat("hist")
        self.hist_mask = cat("hist_mask")
        self.prog = cat("prog")
        self.entry_speed = cat("entry_speed")
        self.routes = RouteArrays.cat(route_parts).to(dev)
        sizes = [len(w["veh"]) for w in parts]
        self._row = torch.cat([w["row0"] + torch.arange(len(w["veh"])) for w in parts]).to(dev)
        self.replica = torch.repeat_interleave(torch.arange(len(parts)),
                                               torch.tensor(sizes)).to(dev)
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._ep_slots = [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:])]
        self._ep_veh = [w["veh"] for w in parts]
        self.veh_np = parts[0]["veh"]
        self.n_replicas = len(parts)
        # per-slot period step at episode step 0 (None: every episode starts at one step)
        starts = [int(ep.start_step) for ep in episodes]
        self._slot_start = (None if len(set(starts)) == 1 else
                            torch.repeat_interleave(torch.tensor(starts), torch.tensor(sizes))
                            .to(dev))
        # light schedules: one for one period; else one table, edges offset per period
        periods = list({id(ep.period): ep.period for ep in episodes}.values())
        if len(periods) == 1:
            self._lights = LightArrays.of(periods[0].lights, dev)
            self._slot_edge_offset = None
        else:
            tables = [LightArrays.of(q.lights, dev).table for q in periods]
            if len({len(t) for t in tables}) != 1:
                raise ValueError("Simulator: the episodes' periods have light schedules of "
                                 f"different edge counts {[len(t) for t in tables]}: "
                                 "periods of one network only")
            self._n_light_edges = len(tables[0])
            off = {id(q): k * self._n_light_edges for k, q in enumerate(periods)}
            self._lights = LightArrays(torch.cat(tables))
            self._slot_edge_offset = torch.repeat_interleave(
                torch.tensor([off[id(ep.period)] for ep in episodes]), torch.tensor(sizes)
            ).to(dev)
        v = int(bounds[-1])
        # 0 pending, 1 active, 2 removed, 3 its episode is over (before the others')
        self.state = torch.zeros(v, dtype=torch.int8, device=dev)
        self.still_s = torch.zeros(v, dtype=torch.float32, device=dev)

    @property
    def route_xy(self) -> torch.Tensor:
        """[M, 2] route points of the window's vehicles (``routes.xy``)."""
        return self.routes.xy

    def waypoints(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Waypoints ahead of the route progress of window slots ``idx`` [N]
        (:meth:`~lasil_pyg.scene.gathers.RouteArrays.waypoints`, as expert scenes).

        Returns ``xy [N, W, 2]``, ``width [N, W]``, ``edge [N]`` (edge at the progress).
        """
        return self.routes.waypoints(self._row.index_select(0, idx),
                                     self.prog.index_select(0, idx), self.n_wp, self.wp_step)

    def _update_progress(self, idx: torch.Tensor, pos: torch.Tensor, moved: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """Advance the route progress of slots ``idx`` [N] to their new positions ``pos``
        (``moved`` [N] = distance driven this step, m) by the rule that made the cache's
        ``prog`` (:meth:`~lasil_pyg.scene.gathers.RouteArrays.advance`).

        Returns the slots' route rows and new progress [N] (for the cross-track error)."""
        row = self._row.index_select(0, idx)
        prog = self.routes.advance(row, self.prog.index_select(0, idx), pos, moved,
                                   float(self.period.route_ds), int(self.cfg.progress_window))
        self.prog.index_copy_(0, idx, prog)
        return row, prog

    def _past_route_end(self, idx: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """[N] bool: progress at the last route point and past it along the final direction."""
        return self.routes.past_end(self._row.index_select(0, idx),
                                    self.prog.index_select(0, idx), pos)

    def corridor(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Route corridor of window slots ``idx`` [N] around their route progress.

        Returns centre-line points ``[N, C, 2]`` and road widths ``[N, C]``, from
        ``corridor_back_m`` behind to ``corridor_ahead_m`` ahead of the progress every
        ``corridor_spacing_m`` (clamped to the route's ends, so short routes repeat their
        end points).
        """
        cfg, ds = self.cfg, float(self.period.route_ds)
        step = max(1, int(round(cfg.corridor_spacing_m / ds)))
        back = int(math.ceil(cfg.corridor_back_m / ds / step))
        ahead = int(math.ceil(cfg.corridor_ahead_m / ds / step))
        k = torch.arange(-back, ahead + 1, device=idx.device) * step
        return self.routes.points(self._row[idx], self.prog[idx], k)

    # --------------------------------------------------------------------- run
    def reset(self, start_step: int, n_steps: int, seeds: list[int] | None = None
              ) -> SimState:
        """Start an episode of at most ``n_steps`` steps from period step ``start_step``.

        Vehicles recorded at ``start_step`` start from their recorded state; the returned
        :class:`SimState` holds the observation of the active vehicles for the policy.

        ``seeds``: run one independent **replica** of the episode per seed, all in this one
        state (default: one replica seeded with ``SimConfig.seed``). Replica ``r`` holds
        slots ``r * V_w .. (r + 1) * V_w - 1``; its vehicles never see another replica's
        (the scene graph links only agents of the same replica) and it draws its random
        numbers from its own generator, in the order a one-replica run of that seed draws
        them, so it reproduces that run up to floating-point summation order.
        """
        if n_steps < 0 or start_step < 0:
            raise ValueError(f"Simulator.run: start_step {start_step} and n_steps {n_steps} "
                             f"must be >= 0")
        seeds = [int(self.cfg.seed)] if seeds is None else [int(x) for x in seeds]
        if not seeds:
            raise ValueError("Simulator.reset: seeds must name at least one replica")
        return self.reset_episodes([Episode(self.period, int(start_step), int(n_steps), x)
                                    for x in seeds])

    def reset_episodes(self, episodes: list[Episode]) -> SimState:
        """Start several independent :class:`Episode` s (of this simulator's period or of
        other periods of the same network, any start steps and lengths) in this one state,
        as :meth:`reset` starts the replicas of one: episode ``e`` holds the slots
        ``_ep_slots[e]``, never sees another episode's vehicles, lives by its own period's
        clock and lights and draws from its own generator (seeded with ``episode.seed``), so
        it reproduces a one-episode run up to floating-point summation order. An episode
        shorter than the longest ends on its last step (its vehicles leave the state, not
        counted as removals). ``SimState.step`` is the first episode's period step."""
        episodes = list(episodes)
        if not episodes:
            raise ValueError("Simulator.reset_episodes: no episode")
        dt, ds = float(self.period.dt), float(self.period.route_ds)
        for i, ep in enumerate(episodes):
            if ep.n_steps < 0 or ep.start_step < 0:
                raise ValueError(f"Simulator: episode {i}: start_step {ep.start_step} and "
                                 f"n_steps {ep.n_steps} must be >= 0")
            if float(ep.period.dt) != dt or float(ep.period.route_ds) != ds:
                raise ValueError(f"Simulator: episode {i}: period {ep.period.period_id!r} has "
                                 f"dt {ep.period.dt} / route_ds {ep.period.route_ds}, the "
                                 f"simulator's period {dt} / {ds}")
        uniform = len({(id(ep.period), ep.start_step, ep.n_steps) for ep in episodes}) == 1
        if not uniform and getattr(self.policy, "finished", None) is not None:
            raise ValueError(f"Simulator: policy {type(self.policy).__name__} decides exits "
                             f"itself (finished); its episodes must share period and start")
        dev = self.device
        self._setup(episodes)
        v = len(self.agents)
        n_max = max(int(ep.n_steps) for ep in episodes)
        T = n_max + 1
        self._start, self._n_steps, self._k = int(episodes[0].start_step), n_max, 0
        self._light_lookup = self._light_table(episodes, T)
        self._ep_start = [int(ep.start_step) for ep in episodes]
        self._ep_n = [int(ep.n_steps) for ep in episodes]
        self._ending: dict[int, list[int]] = {}
        for e, n in enumerate(self._ep_n):
            if n < n_max:
                self._ending.setdefault(n, []).append(e)
        self._gens = []
        for ep in episodes:
            gen = torch.Generator(device=dev)
            gen.manual_seed(int(ep.seed))
            self._gens.append(gen)
        self._gen = self._gens[0]
        self._pos_out = torch.full((T, v, 2), float("nan"), device=dev)
        self._act_out = torch.zeros(T, v, dtype=torch.bool, device=dev)
        self._removal_step = torch.full((v,), -1, dtype=torch.long, device=dev)
        self._removal_code = torch.zeros(v, dtype=torch.int8, device=dev)
        self._stuck_any = torch.zeros(v, dtype=torch.bool, device=dev)
        self._off_any = torch.zeros(v, dtype=torch.bool, device=dev)
        self._off_step = torch.zeros(v, dtype=torch.bool, device=dev)
        self._offroad_at_end = False  # set by _run: one off-road test after the last step
        self._counters = {k: [0] * len(episodes) for k in COUNTERS}
        self._scenes: list = []
        self._memory: list = []
        self._cross: list[torch.Tensor] = []
        self._cross_slot: list[torch.Tensor] = []
        self._timer = _Timer(dev)
        # the compiled arrival / move bookkeeping: decided once per run (the state's dtypes,
        # devices and layout do not change within it)
        self._move_norm = bookkeeping_kernel(self)
        self._arrive_norm = self._arrive_compiled_applies()
        return self._arrive(0)

    def step(self, state: SimState, plan: torch.Tensor | None = None) -> SimState:
        """Advance ``state`` by one step.

        ``plan`` [N, F, 2] (network coordinates, steps ``t+1 .. t+F``) of the active
        vehicles ``state.slots`` comes from the caller (e.g. an RL agent that sampled its
        action from ``state.obs``); None asks the simulator's policy. The plan is guarded
        against NaN, post-processed (projection, LQR; unless the policy opts out) and every
        vehicle moves to its first planned position; then entries, recording and exits of
        the next step happen and its state is returned.
        """
        if state.done:
            raise RuntimeError("Simulator.step: the episode is over (state.done); reset first")
        if state.step != self._start + self._k:
            raise RuntimeError("Simulator.step: state is not the simulator's current state")
        self._off_step.zero_()
        if state.slots.numel():
            self._move(state.slots, state.step, state.obs, plan)
        self._k += 1
        return self._arrive(self._k)

    def rollout(self) -> Rollout:
        """The :class:`Rollout` of the episode since :meth:`reset` (steps simulated so far);
        with several replicas use :meth:`rollouts`."""
        if self.n_replicas != 1:
            raise RuntimeError(f"Simulator.rollout: the episode has {self.n_replicas} "
                               f"replicas; use rollouts()")
        return self.rollouts()[0]

    def rollouts(self) -> list[Rollout]:
        """One :class:`Rollout` per replica of the episode since :meth:`reset`.

        The stage timings of a multi-replica episode are shared: each replica's
        ``timings`` / ``cpu_timings`` are the episode's divided by the number of replicas
        (its share)."""
        T = self._k + 1
        cfg, R = self.cfg, self.n_replicas
        if cfg.memory_every:
            self._memory.append((int(self._start + self._k), round(_rss_mb(), 1)))
        pos = self._pos_out[:T].cpu().numpy()
        act = self._act_out[:T].cpu().numpy()
        enter = self.enter_step.cpu().numpy()
        rstep, rcode = self._removal_step.cpu().numpy(), self._removal_code.cpu().numpy()
        stuck, off = self._stuck_any.cpu().numpy(), self._off_any.cpu().numpy()
        cross = torch.cat(self._cross).cpu().numpy() if self._cross else np.zeros(0, np.float32)
        if R == 1:
            crosses, scenes = [cross], [self._scenes]
        else:
            rep = (self.replica[torch.cat(self._cross_slot)].cpu().numpy() if self._cross
                   else np.zeros(0, np.int64))
            crosses = [cross[rep == r] for r in range(R)]
            scenes = _split_scenes(self._scenes, R)
        out = []
        for r in range(R):
            sl = slice(*self._ep_slots[r])
            t_r = min(self._k, self._ep_n[r]) + 1  # an episode shorter than the longest
            start = self._ep_start[r]
            end = start + t_r - 1
            out.append(Rollout(
                start_step=int(start),
                steps=np.arange(start, start + t_r, dtype=np.int64),
                agents=self._ep_veh[r].copy(),
                pos=np.ascontiguousarray(pos[:t_r, sl]),
                active=np.ascontiguousarray(act[:t_r, sl]),
                removal_step=rstep[sl], removal_code=rcode[sl],
                entry_step=np.where(enter[sl] <= end, enter[sl], -1),
                stuck=stuck[sl], offroad=off[sl],
                counters={k: v[r] for k, v in self._counters.items()},
                timings={k: v / R for k, v in self._timer.total.items()},
                cpu_timings={k: v / R for k, v in self._timer.cpu.items()},
                memory_mb=list(self._memory),
                scenes=scenes[r],
                dt=float(self.period.dt),
                cross_track=crosses[r],
            ))
        return out

    def _count(self, name: str, slots: torch.Tensor) -> None:
        """Add one event per slot in ``slots`` [n] to counter ``name`` of its replica."""
        c = self._counters[name]
        if self.n_replicas == 1:
            c[0] += int(slots.numel())
        elif slots.numel():
            per = torch.bincount(self.replica[slots], minlength=self.n_replicas).tolist()
            for r, n in enumerate(per):
                c[r] += n

    def run(self, start_step: int, n_steps: int, progress: bool = False,
            callback: Callable[[int, Simulator], None] | None = None) -> Rollout:
        """Simulate ``n_steps`` steps from period step ``start_step`` with the simulator's
        policy (:meth:`reset`, then :meth:`step` until done).

        ``callback(step, simulator)`` (optional) runs after each step, e.g. for a live view.
        """
        self._run(self.reset(start_step, n_steps), progress, callback)
        return self.rollout()

    def run_replicas(self, start_step: int, n_steps: int, seeds: list[int],
                     progress: bool = False) -> list[Rollout]:
        """:meth:`run` once per seed, all replicas stepped together as one batch (one scene
        graph, one policy forward, one projection and LQR call per step; see :meth:`reset`).
        Returns one :class:`Rollout` per seed, as one :meth:`run` with ``SimConfig.seed`` =
        that seed returns it (up to floating-point summation order)."""
        self._run(self.reset(start_step, n_steps, seeds), progress, None)
        return self.rollouts()

    def run_episodes(self, episodes: list[Episode], progress: bool = False) -> list[Rollout]:
        """Several :class:`Episode` s (any periods of this network, starts, lengths and
        seeds) stepped together as one state (:meth:`reset_episodes`): one scene graph,
        policy forward, projection and LQR call per step for all. Returns one
        :class:`Rollout` per episode, as a one-episode :meth:`run` of it returns it (up to
        floating-point summation order)."""
        self._run(self.reset_episodes(episodes), progress, None)
        return self.rollouts()

    def _run(self, state: SimState, progress: bool,
             callback: Callable[[int, Simulator], None] | None) -> None:
        start_step, n_steps = self._start, self._n_steps
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", dynamic_ncols=True)
        # the per-step SimState.offroad is only read by step() callers (RL); a whole run
        # tests the recorded moves in a few large calls instead (same counts and flags)
        self._offroad_at_end = self.surface is not None
        while not state.done:
            s, n_active = state.step, int(state.slots.numel())
            state = self.step(state)
            if self.cfg.memory_every and (s - start_step) % self.cfg.memory_every == 0:
                self._memory.append((int(s), round(_rss_mb(), 1)))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(active=n_active, refresh=False)
            if callback is not None:
                callback(s, self)
            self._timer.lap("bookkeeping")
        if self._offroad_at_end:
            self._offroad_of_moves()
            self._offroad_at_end = False
            self._timer.lap("bookkeeping")
        if bar is not None:
            bar.close()

    def _offroad_of_moves(self, points_per_call: int = 1 << 20) -> None:
        """The off-road test of every move of the episode so far, as :meth:`_move` does it
        step by step: the slots that moved into step ``k`` are those active at both ``k - 1``
        and ``k`` (an entering vehicle was not active before; one that left is not after).
        Steps go in chunks of about ``points_per_call`` positions (bounded memory)."""
        T, v = self._k + 1, max(len(self.agents), 1)
        chunk = max(1, points_per_call // v)
        for k0 in range(1, T, chunk):
            k1 = min(T, k0 + chunk)
            moved = self._act_out[k0:k1] & self._act_out[k0 - 1:k1 - 1]  # [K, V]
            ks, slots = torch.nonzero(moved, as_tuple=True)
            if not slots.numel():
                continue
            pts = self._pos_out[k0:k1][ks, slots]
            d = self.surface.distance_to_road(pts.cpu().numpy())
            off = slots[torch.as_tensor(np.asarray(d) > self.cfg.offroad_distance,
                                        device=self.device)]
            self._count("offroad", off)
            self._off_any.index_fill_(0, off, True)

    def _arrive(self, k: int) -> SimState:
        """Entries, recording and exits at episode step ``k``; the state there."""
        cfg, dev = self.cfg, self.device
        s = self._start + k
        # each slot's period step (its episode's clock)
        s_slot = s if self._slot_start is None else self._slot_start + k
        finished = getattr(self.policy, "finished", None)
        fused = None if finished is not None else self._arrive_kernel()
        if fused is not None:  # entries, record and exits compiled (bit-identical, tested)
            return self._arrive_compiled(k, s, fused)
        # 1. entries
        entering = (self.state == 0) & (self.enter_step == s_slot)
        n_enter = int(entering.sum())
        if n_enter:
            self.state[entering] = 1
            self._count("initial" if k == 0 else "entries", torch.nonzero(entering).squeeze(1))
        active = self.state == 1
        # 2. record
        cur = self.hist[:, -1]
        self._pos_out[k] = torch.where(active[:, None], cur, self._pos_out[k])
        self._act_out[k] = active
        # 3. exits
        idx = torch.nonzero(active).squeeze(1)
        exited = torch.zeros_like(active)
        if idx.numel():
            here = cur.index_select(0, idx)
            if finished is not None:
                done = finished(self.agents[idx], s).to(dev)
                code = torch.full_like(idx, REASONS.index("end_of_log"))
            else:
                goal = (here - self.dest.index_select(0, idx)).norm(dim=1) <= cfg.goal_threshold
                eor = self._past_route_end(idx, here) & ~goal
                done = goal | eor
                code = torch.where(goal, REASONS.index("goal"), REASONS.index("end_of_route"))
            if bool(done.any()):
                gone = idx[done]
                self.state[gone] = 2
                self._removal_step[gone] = s if self._slot_start is None else s_slot[gone]
                self._removal_code[gone] = code[done].to(torch.int8)
                exited[gone] = True
                idx = idx[~done]
        return self._arrived(k, s, idx, entering, exited, n_enter)

    def _arrive_kernel(self) -> bool | None:
        """The compiled arrival's ``fused_norm`` flag for this run, or None (the torch ops;
        also when ``LASIL_PYG_PURE_SCENE`` was set after the reset)."""
        return None if scene_kernel() is None else self._arrive_norm

    def _arrive_compiled_applies(self) -> bool | None:
        """The arrival's flag, decided at reset: the move bookkeeping's (the shared state's
        tests and the norm probe), and float32 destinations and route points, int8 states
        and codes, int64 steps, contiguous, on the CPU; else None."""
        fused = self._move_norm
        if fused is None or not (
                self.dest.dtype == self.routes.xy.dtype == torch.float32
                and self.state.dtype == self._removal_code.dtype == torch.int8
                and self.enter_step.dtype == self._removal_step.dtype == self.prog.dtype
                == torch.long and self.routes.xy.device.type == "cpu"
                and all(t.is_contiguous() for t in (
                    self.dest, self.enter_step, self._removal_step, self._removal_code,
                    self.prog, self._row, self.routes.xy, self.routes.start,
                    self.routes.length))):
            return None
        return fused

    def _arrive_compiled(self, k: int, s: int, fused: bool) -> SimState:
        """:meth:`_arrive`'s entries, record and exits in the compiled kernel."""
        v = len(self.agents)
        entering = torch.empty(v, dtype=torch.bool)
        exited = torch.empty(v, dtype=torch.bool)
        slots = torch.empty(v, dtype=torch.long)
        start = None if self._slot_start is None else self._slot_start.numpy()
        n_enter, n_idx = scene_kernel().arrive(
            self.state.numpy(), self.enter_step.numpy(), start,
            k if start is not None else s, self.hist.numpy(), self.dest.numpy(),
            self._pos_out[k].numpy(), self._act_out[k].numpy(), self._removal_step.numpy(),
            self._removal_code.numpy(), self.routes.xy.numpy(), self.routes.start.numpy(),
            self.routes.length.numpy(), self._row.numpy(), self.prog.numpy(),
            float(self.cfg.goal_threshold), fused, entering.numpy(), exited.numpy(),
            slots.numpy())
        if n_enter:
            self._count("initial" if k == 0 else "entries", torch.nonzero(entering).squeeze(1))
        return self._arrived(k, s, slots[:n_idx], entering, exited, n_enter)

    def _arrived(self, k: int, s: int, idx: torch.Tensor, entering: torch.Tensor,
                 exited: torch.Tensor, n_enter: int) -> SimState:
        """The rest of :meth:`_arrive`: episodes ending at step ``k``, the observation."""
        for e in self._ending.get(k, ()):  # episodes whose last step this is
            lo, hi = self._ep_slots[e]
            self.state[lo:hi].masked_fill_(self.state[lo:hi] < 2, 3)
            idx = idx[(idx < lo) | (idx >= hi)]
        self._timer.lap("bookkeeping")
        over = k >= self._n_steps
        obs = self.observe(idx, s) if (idx.numel() and not over) else None
        return SimState(step=int(s), slots=idx, obs=obs, entered=entering, exited=exited,
                        done=bool(over), position=self._pos_out[k],
                        offroad=(None if self.surface is None or self._offroad_at_end
                                 else self._off_step.clone()),
                        info={"active": int(idx.numel()), "entered": n_enter,
                              "exited": int(exited.sum())})

    def _light_table(self, episodes: list[Episode], n_steps: int
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, int] | None:
        """The light state of every signalised edge at every step of the run, computed once.

        One block per distinct episode clock and schedule (period, start step): block ``g``
        row ``k * (L + 1) + j`` is :func:`~lasil_pyg.scene.gathers.light_state` of the
        ``j``-th of the ``L`` edges with a light in some episode's schedule at step
        ``start + k`` (row ``L``: every other edge, "no light", which ``light_state`` gives
        as ``(LIGHT_NONE, 0, 0, 0)`` for any edge without a light when the cycles and green
        durations are >= 0 and finite: checked here, else no table). The same function of
        the same float64 inputs, elementwise, so a lookup equals the per-step call bit for
        bit (tested), for ~6 ops per step instead of ~25.

        Returns ``(table [rows, 4] float32, edge -> j [E + 1] long (index E: edges outside
        [0, E)), slot block offsets [V] long or None for one block, L + 1)``, or None above
        :data:`LIGHT_TABLE_BUDGET_MB` (the per-step call runs then)."""
        dev, dt = self.device, float(self.period.dt)
        groups: dict[tuple, int] = {}
        for ep in episodes:
            groups.setdefault((id(ep.period), int(ep.start_step)), len(groups))
        periods = {id(ep.period): ep.period for ep in episodes}
        schedules = {pid: LightArrays.of(q.lights, dev) for pid, q in periods.items()}
        n_edges = len(next(iter(schedules.values())).table)
        for q in schedules.values():  # cycles and green durations >= 0 (see above), finite
            if not bool(q.table.isfinite().all() & (q.table[:, 0::2] >= 0).all()):
                return None
        lit = torch.zeros(n_edges, dtype=torch.bool, device=dev)
        for sched in schedules.values():
            lit |= sched.table[:, 0] > 0
        lit_edges = torch.nonzero(lit).squeeze(1)
        width = len(lit_edges) + 1
        rows = n_steps * width
        if len(groups) * rows * 16 > LIGHT_TABLE_BUDGET_MB * 2**20:
            return None
        slot = torch.full((n_edges + 1,), width - 1, dtype=torch.long, device=dev)
        slot[lit_edges] = torch.arange(width - 1, device=dev)
        edge = torch.cat([lit_edges, lit_edges.new_tensor([-1])])  # -1: "no light"
        table = torch.empty(len(groups) * rows, 4, device=dev)
        chunk = max(1, (1 << 18) // width)  # steps per call: bounded temporaries
        for (pid, start), g in groups.items():
            for k0 in range(0, n_steps, chunk):
                k1 = min(n_steps, k0 + chunk)
                k = torch.arange(k0, k1, device=dev).repeat_interleave(width)
                t = (k + start).to(torch.float64) * dt  # as the per-step call's step * dt
                lo = g * rows + k0 * width
                table[lo:lo + len(k)] = schedules[pid].state(edge.repeat(k1 - k0), t)
        base = None
        if len(groups) > 1:
            g = torch.tensor([groups[(id(ep.period), int(ep.start_step))] for ep in episodes])
            sizes = torch.tensor([hi - lo for lo, hi in self._ep_slots])
            base = (torch.repeat_interleave(g, sizes) * rows).to(dev)
        return table, slot, base, width

    def _light_of(self, idx: torch.Tensor, edge: torch.Tensor, s: int) -> torch.Tensor:
        """[N, 4] light state of slots ``idx`` on ``edge`` at the first episode's step ``s``,
        each by its own episode's clock and period schedule (from the run's table where
        there is one, :meth:`_light_table`)."""
        lookup = getattr(self, "_light_lookup", None)  # built by reset, dropped by _setup
        k = s - self._start if lookup is not None else -1
        if lookup is not None and 0 <= k < self._n_steps + 1:
            table, slot, base, width = lookup
            n_edges = len(slot) - 1
            known = (edge >= 0) & (edge < n_edges)
            row = slot.index_select(0, torch.where(known, edge, n_edges)).add_(k * width)
            if base is not None:
                row.add_(base.index_select(0, idx))
            return table.index_select(0, row)
        dt = self.period.dt
        if self._slot_start is None:
            t = s * dt
        else:
            step = self._slot_start.index_select(0, idx) + (s - self._start)
            t = step.to(torch.float64) * dt
        if self._slot_edge_offset is not None:
            known = (edge >= 0) & (edge < self._n_light_edges)
            edge = torch.where(known, edge + self._slot_edge_offset.index_select(0, idx), -1)
        return self._lights.state(edge, t)

    def observe(self, idx: torch.Tensor, s: int) -> Observation:
        """Observation of window slots ``idx`` [N] (ascending) at period step ``s``, with the
        replicas' generators (and, for several replicas, each agent's replica)."""
        # index_select: the same copies as x[idx], at a third of advanced indexing's cost
        def take(t: torch.Tensor) -> torch.Tensor:
            return t.index_select(0, idx)

        wp, width, edge = self.waypoints(idx)
        past, mask = take(self.hist), take(self.hist_mask)
        has_prev = mask[:, -2]
        speed = torch.where(has_prev, (past[:, -1] - past[:, -2]).norm(dim=1) / self.period.dt,
                            take(self.entry_speed))
        return Observation(
            step=int(s), agents=take(self.agents), past_world=past, past_mask=mask,
            vtype=take(self.vtype), dest=take(self.dest),
            waypoints=wp, waypoint_width=width, light=self._light_of(idx, edge, s),
            dt=float(self.period.dt), sample=self.cfg.sample, generator=self._gen, speed=speed,
            **({} if self.n_replicas == 1 else
               {"batch": take(self.replica), "generators": self._gens}))

    def _move(self, idx: torch.Tensor, s: int, obs: Observation,
              plan: torch.Tensor | None) -> None:
        """Plan (unless given), guard, post-process and move the active slots ``idx``."""
        cfg, dt, timer = self.cfg, float(self.period.dt), self._timer
        post = bool(getattr(self.policy, "postprocess", True))
        cur = obs.current
        timer.lap("bookkeeping")
        if plan is None:
            scene_cfg = getattr(self.policy, "scene_cfg", None)
            if scene_cfg is not None:
                with neighbour_search_clock() as nb:
                    obs.scene(scene_cfg)
                timer.lap("scene")
                timer.move("scene", "neighbours", nb[0], nb[1])
            plan = self.policy.plan(obs)
        plan = plan.to(self.device, torch.float32)
        timer.lap("policy")
        if plan.ndim != 3 or plan.shape[0] != idx.numel() or plan.shape[2] != 2:
            raise ValueError(f"policy {type(self.policy).__name__}: plan must be "
                             f"[{idx.numel()}, F, 2], got {tuple(plan.shape)}")
        # one float64 reduction decides the common all-finite case (no [N, F, 2] bool tensor)
        if bool(torch.isfinite(plan.sum(dtype=torch.float64))):
            bad = torch.zeros(plan.shape[0], dtype=torch.bool, device=plan.device)
            n_bad = 0
        else:
            bad = ~torch.isfinite(plan).all(dim=2).all(dim=1)
            n_bad = int(bad.sum())
        if n_bad:
            plan = torch.where(bad[:, None, None], cur[:, None, :], plan)
        if post:
            plan = self.post.project(plan, lambda: self.corridor(idx))
        timer.lap("projection")
        if post:
            # v0: backward difference; a just-entered vehicle (no history) has its recorded
            # entry speed, pointing at its first planned position.
            plan = self.post.smooth(plan, cur, obs.past_world[:, -2],
                                    obs.past_mask[:, -2:].all(dim=1), obs.speed)
        timer.lap("lqr")
        new = plan[:, 0]
        if not bool(torch.isfinite(new.sum(dtype=torch.float64))):
            bad2 = ~torch.isfinite(new).all(dim=1)
        else:
            bad2 = torch.zeros(new.shape[0], dtype=torch.bool, device=new.device)
        if bool(bad2.any()):  # e.g. the surface or a non-finite velocity produced NaN
            new = torch.where(bad2[:, None], cur, new)
            bad = bad | bad2
            n_bad = 1
        if n_bad:
            self._count("nan_guard", idx[bad])
        self._count("agent_steps", idx)
        # idx is int64, new and cur float32 here, as the state
        kernel = scene_kernel()
        fused = None if kernel is None else self._move_norm
        if fused is not None:  # the same bookkeeping, compiled (bit-identical, tested)
            moved = torch.empty(idx.shape[0])
            is_stuck = torch.empty(idx.shape[0], dtype=torch.bool)
            kernel.bookkeep(idx.numpy(), new.contiguous().numpy(), cur.contiguous().numpy(),
                            self.hist.numpy(), self.hist_mask.numpy(), self.still_s.numpy(),
                            self._stuck_any.numpy(), moved.numpy(), is_stuck.numpy(), dt,
                            float(cfg.stuck_speed), float(cfg.stuck_after_s) - 1e-6, fused)
            row, prog = self._update_progress(idx, new, moved)
        else:
            # move: shift the history, append the new position (idx is unique and ascending:
            # index_select / index_copy_ / index_fill_ do what x[idx] (=) does, for less)
            hist, mask = self.hist.index_select(0, idx), self.hist_mask.index_select(0, idx)
            self.hist.index_copy_(0, idx, torch.cat([hist[:, 1:], new[:, None]], dim=1))
            self.hist_mask.index_copy_(0, idx, torch.cat(
                [mask[:, 1:], torch.ones_like(mask[:, :1])], dim=1))
            moved = (new - cur).norm(dim=1)
            row, prog = self._update_progress(idx, new, moved)
            speed = moved / dt
            still = torch.where(speed < cfg.stuck_speed, self.still_s.index_select(0, idx) + dt,
                                torch.zeros_like(speed))
            self.still_s.index_copy_(0, idx, still)
            is_stuck = still >= cfg.stuck_after_s - 1e-6
        self._cross.append((new - self.routes.point_at(row, prog)).norm(dim=1))
        if self.n_replicas > 1:
            self._cross_slot.append(idx)
        stuck = idx[is_stuck]
        self._count("stuck", stuck)
        if fused is None:
            self._stuck_any.index_fill_(0, stuck, True)
        if self.surface is not None and not self._offroad_at_end:
            d = self.surface.distance_to_road(new.detach().cpu().numpy())
            off = idx[torch.as_tensor(np.asarray(d) > cfg.offroad_distance, device=self.device)]
            self._count("offroad", off)
            self._off_any.index_fill_(0, off, True)
            self._off_step.index_fill_(0, off, True)  # zeroed at the start of the step
        if cfg.record_scenes and obs.has_scene:
            with torch.inference_mode(False):
                scene = obs._scene.clone().to("cpu")
                self._scenes.append(scene if self.n_replicas == 1 else (scene, obs.batch.cpu()))
        timer.lap("bookkeeping")


def bookkeeping_kernel(sim: Simulator) -> bool | None:
    """The compiled move bookkeeping's ``fused_norm`` flag for ``sim``'s run (``lasil_pyg/
    scene/_frame_kernel.c``: history shift, distance moved, standing-still time, stuck
    flags), or None where the torch ops run: the kernel is not built, ``LASIL_PYG_PURE_SCENE``
    is set, the state is not on the CPU in float32 / bool, contiguous, or neither norm
    rounding reproduces torch's ``(new - cur).norm(dim=1)`` (probed once per process: ATen's
    vectorised kernels round it as ``sqrt(fma(y, y, x * x))``, the scalar ones as
    ``sqrt(x * x + y * y)``). The step's positions are float32 and its slots int64 by
    construction (the plan is cast, the history is the state)."""
    if scene_kernel() is None:
        return None
    state = (sim.hist, sim.hist_mask, sim.still_s, sim._stuck_any)
    if not (sim.hist.device.type == "cpu"
            and sim.hist.dtype == sim.still_s.dtype == torch.float32
            and sim.hist_mask.dtype == sim._stuck_any.dtype == torch.bool
            and all(t.is_contiguous() for t in state)):
        return None
    return norm2_rounding()


def agent_steps_per_second(rollout: Rollout) -> float:
    """Simulated agent-steps per second of wall time over all stages."""
    total = sum(rollout.timings.values())
    return rollout.counters.get("agent_steps", 0) / total if total > 0 else math.nan
