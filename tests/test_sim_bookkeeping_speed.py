"""The simulator's bookkeeping speed-ups (index_select / index_copy_ instead of advanced
indexing, the end-of-route test only on slots at their route's end, the route rows and
progress reused within a step) give bit-identical rollouts.

Each reference below is the method the optimised one replaced, kept verbatim (only renamed,
and the first line wrapped); the tests patch all of them back in and compare every Rollout
field of the same runs, bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_sim import NoisyCV

from lasil_pyg.data.toy import make_toy_period
from lasil_pyg.scene import SceneConfig
from lasil_pyg.scene.graph import neighbour_search_clock
from lasil_pyg.sim.policies import ConstantVelocityPolicy, LearnedPolicy, Observation
from lasil_pyg.sim.simulator import REASONS, SimConfig, SimState, Simulator


def _waypoints_reference(self, idx: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Waypoints ahead of the route progress of window slots ``idx`` [N]
    (:meth:`~lasil_pyg.scene.gathers.RouteArrays.waypoints`, as expert scenes).

    Returns ``xy [N, W, 2]``, ``width [N, W]``, ``edge [N]`` (edge at the progress).
    """
    return self.routes.waypoints(self._row[idx], self.prog[idx], self.n_wp, self.wp_step)


def _update_progress_reference(self, idx: torch.Tensor, pos: torch.Tensor, moved: torch.Tensor
                     ) -> None:
    """Advance the route progress of slots ``idx`` [N] to their new positions ``pos``
    (``moved`` [N] = distance driven this step, m) by the rule that made the cache's
    ``prog`` (:meth:`~lasil_pyg.scene.gathers.RouteArrays.advance`)."""
    self.prog[idx] = self.routes.advance(self._row[idx], self.prog[idx], pos, moved,
                                         float(self.period.route_ds),
                                         int(self.cfg.progress_window))


def _past_route_end_reference(self, idx: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """[N] bool: progress at the last route point and past it along the final direction."""
    return self.routes.past_end(self._row[idx], self.prog[idx], pos)


def _arrive_reference(self, k: int) -> SimState:
    """Entries, recording and exits at episode step ``k``; the state there."""
    cfg, dev = self.cfg, self.device
    s = self._start + k
    # 1. entries
    entering = (self.state == 0) & (self.enter_step == s)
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
        here = cur[idx]
        finished = getattr(self.policy, "finished", None)
        if finished is not None:
            done = finished(self.agents[idx], s).to(dev)
            code = torch.full_like(idx, REASONS.index("end_of_log"))
        else:
            goal = (here - self.dest[idx]).norm(dim=1) <= cfg.goal_threshold
            eor = self._past_route_end(idx, here) & ~goal
            done = goal | eor
            code = torch.where(goal, REASONS.index("goal"), REASONS.index("end_of_route"))
        if bool(done.any()):
            gone = idx[done]
            self.state[gone] = 2
            self._removal_step[gone] = s
            self._removal_code[gone] = code[done].to(torch.int8)
            exited[gone] = True
            idx = idx[~done]
    self._timer.lap("bookkeeping")
    over = k >= self._n_steps
    obs = self.observe(idx, s) if (idx.numel() and not over) else None
    return SimState(step=int(s), slots=idx, obs=obs, entered=entering, exited=exited,
                    done=bool(over), position=self._pos_out[k],
                    offroad=None if self.surface is None else self._off_step.clone(),
                    info={"active": int(idx.numel()), "entered": n_enter,
                          "exited": int(exited.sum())})


def _observe_reference(self, idx: torch.Tensor, s: int) -> Observation:
    """Observation of window slots ``idx`` [N] (ascending) at period step ``s``, with the
    replicas' generators (and, for several replicas, each agent's replica)."""
    wp, width, edge = self.waypoints(idx)
    past, mask = self.hist[idx], self.hist_mask[idx]
    has_prev = mask[:, -2]
    speed = torch.where(has_prev, (past[:, -1] - past[:, -2]).norm(dim=1) / self.period.dt,
                        self.entry_speed[idx])
    return Observation(
        step=int(s), agents=self.agents[idx], past_world=past, past_mask=mask,
        vtype=self.vtype[idx], dest=self.dest[idx],
        waypoints=wp, waypoint_width=width, light=self.light_state(edge, s * self.period.dt),
        dt=float(self.period.dt), sample=self.cfg.sample, generator=self._gen, speed=speed,
        **({} if self.n_replicas == 1 else
           {"batch": self.replica[idx], "generators": self._gens}))


def _move_reference(self, idx: torch.Tensor, s: int, obs: Observation,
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
    # move: shift the history, append the new position
    self.hist[idx] = torch.cat([self.hist[idx, 1:], new[:, None]], dim=1)
    self.hist_mask[idx] = torch.cat(
        [self.hist_mask[idx, 1:], torch.ones_like(self.hist_mask[idx, :1])], dim=1)
    moved = (new - cur).norm(dim=1)
    self._update_progress(idx, new, moved)
    self._cross.append(
        (new - self.routes.point_at(self._row[idx], self.prog[idx])).norm(dim=1))
    if self.n_replicas > 1:
        self._cross_slot.append(idx)
    speed = moved / dt
    still = torch.where(speed < cfg.stuck_speed, self.still_s[idx] + dt,
                        torch.zeros_like(speed))
    self.still_s[idx] = still
    is_stuck = still >= cfg.stuck_after_s - 1e-6
    self._count("stuck", idx[is_stuck])
    self._stuck_any[idx] |= is_stuck
    if self.surface is not None:
        d = self.surface.distance_to_road(new.detach().cpu().numpy())
        off = torch.as_tensor(np.asarray(d) > cfg.offroad_distance, device=self.device)
        self._count("offroad", idx[off])
        self._off_any[idx] |= off
        self._off_step[idx] = off
    if cfg.record_scenes and obs.has_scene:
        with torch.inference_mode(False):
            scene = obs._scene.clone().to("cpu")
            self._scenes.append(scene if self.n_replicas == 1 else (scene, obs.batch.cpu()))
    timer.lap("bookkeeping")


_REFERENCES = {"waypoints": _waypoints_reference, "_update_progress": _update_progress_reference,
               "_past_route_end": _past_route_end_reference, "_arrive": _arrive_reference,
               "observe": _observe_reference, "_move": _move_reference}


class StopAndNaN(ConstantVelocityPolicy):
    """Every third agent holds its position (stuck), every fifth plans NaN (the guard)."""

    def plan(self, obs):
        out = super().plan(obs)
        out[::3] = obs.current[::3, None]
        out[1::5, 2] = float("nan")
        return out


def _bits(a) -> tuple:
    a = np.ascontiguousarray(a)
    return a.dtype, a.shape, a.tobytes()


def _assert_same(got, ref):
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        for name in ("steps", "agents", "pos", "active", "removal_step", "removal_code",
                     "entry_step", "stuck", "offroad", "cross_track"):
            assert _bits(getattr(g, name)) == _bits(getattr(r, name)), name
        assert g.counters == r.counters
        assert (g.start_step, g.dt) == (r.start_step, r.dt)
        assert len(g.scenes) == len(r.scenes)
        for sg, sr in zip(g.scenes, r.scenes):
            assert sorted(sg.keys()) == sorted(sr.keys())
            for key in sg.keys():
                a, b = sg[key], sr[key]
                if isinstance(a, torch.Tensor):
                    assert _bits(a.numpy()) == _bits(b.numpy()), key
                else:
                    assert a == b, key


def _both(monkeypatch, make, run):
    """``run(make())`` with the current methods and with the references patched in."""
    got = run(make())
    with monkeypatch.context() as m:
        for name, fn in _REFERENCES.items():
            m.setattr(Simulator, name, fn)
        # the reference _move tests off-road every step: no second test after the run
        # (so the run's deferred test is compared with the per-step one as well)
        m.setattr(Simulator, "_offroad_of_moves", lambda self: None)
        ref = run(make())
    return got, ref


@pytest.fixture(scope="module")
def toy_mod():
    return make_toy_period(n_vehicles=30, n_total_steps=200, seed=3)


@pytest.mark.parametrize("policy, cfg", [
    (NoisyCV(), SimConfig(seed=7)),  # entries, goal exits
    (NoisyCV(std=0.5, lateral=3.0), SimConfig(project=False, seed=2)),  # off-road
    (StopAndNaN(), SimConfig(stuck_after_s=2.0)),  # stuck, NaN guard
])
def test_rollouts_bit_equal(monkeypatch, toy_mod, policy, cfg):
    period, road = toy_mod
    got, ref = _both(monkeypatch, lambda: Simulator(period, road, policy, cfg),
                     lambda sim: [sim.run(0, 180)])
    _assert_same(got, ref)
    counters = got[0].counters
    assert counters["agent_steps"] > 0 and counters["entries"] > 0


def test_end_of_route_bit_equal(monkeypatch):
    period, road = make_toy_period(n_vehicles=6, n_total_steps=120, seed=1)
    period.pos = period.pos.copy()
    last = period.offset + period.n_steps - 1
    period.pos[last, 1] += 50.0  # destinations off the route: they drive off its end
    got, ref = _both(monkeypatch,
                     lambda: Simulator(period, None, ConstantVelocityPolicy(),
                                       SimConfig(lqr=False)),
                     lambda sim: [sim.run(0, 119)])
    _assert_same(got, ref)
    assert (got[0].removal_code == REASONS.index("end_of_route")).any()


def test_learned_replicas_and_scenes_bit_equal(monkeypatch, toy_mod):
    from lasil_pyg.features import FeatureLayout
    from lasil_pyg.models.policy import GaussianPolicy

    period, road = toy_mod
    torch.manual_seed(0)
    scene_cfg = SceneConfig(origin_noise_std=1.0)
    policy = LearnedPolicy(GaussianPolicy(16, layout=FeatureLayout(), cv_residual=True),
                           scene_cfg)
    cfg = SimConfig(record_scenes=True, stuck_after_s=1.0)
    make = lambda: Simulator(period, road, policy, cfg, scene_cfg)  # noqa: E731
    got, ref = _both(monkeypatch, make, lambda sim: sim.run_replicas(30, 40, [3, 4, 5]))
    _assert_same(got, ref)
    got, ref = _both(monkeypatch, make, lambda sim: [sim.run(30, 20)])
    _assert_same(got, ref)
    assert got[0].scenes


def test_reset_step_states_bit_equal(monkeypatch, toy_mod):
    """The SimState of every step (slots, entered/exited, position, off-road) is the same."""
    period, road = toy_mod

    def run(sim):
        out, state = [], sim.reset(0, 60)
        while True:
            out.append([t.numpy().copy() for t in (state.slots, state.entered, state.exited,
                                                   state.position, state.offroad)])
            if state.done:
                return out
            state = sim.step(state)

    got, ref = _both(monkeypatch, lambda: Simulator(period, road, NoisyCV(lateral=2.0),
                                                    SimConfig(project=False)), run)
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        assert [_bits(a) for a in g] == [_bits(a) for a in r]
