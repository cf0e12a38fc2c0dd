"""The compiled frame features of ``build_scene`` (``lasil_pyg/scene/_frame_kernel.c``).

Every scene it builds must be bit-identical to the torch ops' (the path that runs on a GPU,
with gradients, or with ``LASIL_PYG_PURE_SCENE=1``): past, future, context, origin, heading
and edge features, signed zeros included; the same errors for bad inputs, and nothing drawn
from the generator before them. Tests that need the compiled module skip when it is not
built; the fallback tests run either way.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lasil_pyg.constants import VEHICLE_TYPES
from lasil_pyg.scene import build as B
from lasil_pyg.scene import build_scene, gathers
from lasil_pyg.scene import kernel as scene_kernel_module
from lasil_pyg.scene.layout import SceneConfig

K = scene_kernel_module._KERNEL  # the compiled module, None when not built
needs_kernel = pytest.mark.skipif(
    K is None, reason="lasil_pyg.scene._frame_kernel is not built (no C compiler "
    "when the package was installed; `python setup.py build_ext --inplace` builds it)")

@pytest.fixture(autouse=True)
def _kernel_by_default(monkeypatch):
    """The kernel's variant unless a test sets LASIL_PYG_PURE_SCENE itself (so the file
    also passes where the switch is set for the whole run)."""
    monkeypatch.delenv(B.PURE_SCENE_ENV, raising=False)


FIELDS = ("past", "past_mask", "ctx", "future", "future_mask", "origin", "heading", "agent",
          "vtype", "edge_index", "edge_attr")


def _bits(t: torch.Tensor) -> torch.Tensor:
    ints = {torch.float32: torch.int32, torch.float64: torch.int64}.get(t.dtype)
    return t.contiguous().view(ints) if ints is not None else t


def _assert_same(a, b) -> None:
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and x.dtype == y.dtype, f
        assert torch.equal(_bits(x), _bits(y)), f


def _inputs(seed: int, n: int = 40, dtype=torch.float32, masked_past: bool = True,
            future: str = "partial", degenerate: bool = True, cfg: SceneConfig | None = None):
    """Random world-frame inputs of ``n`` agents in a 300 m square, with masked past points
    holding NaN junk, futures none / all / partially observed (NaN junk where masked), a few
    agents whose destination is within 1 m (the displacement heading), light codes with
    halves (round half to even) and unknown times."""
    cfg = cfg or SceneConfig()
    g = torch.Generator().manual_seed(seed)
    P, F, W = cfg.n_past, cfg.n_future, cfg.n_waypoints
    cur = torch.rand(n, 1, 2, generator=g, dtype=torch.float64) * 300
    step = torch.randn(n, 1, 2, generator=g, dtype=torch.float64) * 1.5
    k = torch.arange(-P + 1, 1, dtype=torch.float64).view(1, P, 1)
    past = (cur + k * step + 0.1 * torch.randn(n, P, 2, generator=g, dtype=torch.float64))
    pmask = torch.ones(n, P, dtype=torch.bool)
    if masked_past:
        pmask[:, :-1] = torch.rand(n, P - 1, generator=g) > 0.3
        past[~pmask] = float("nan")  # junk where masked: never read
    kf = torch.arange(1, F + 1, dtype=torch.float64).view(1, F, 1)
    fut = cur + kf * step
    fmask = None
    if future == "none":
        fut = None
    elif future == "partial":
        fmask = torch.rand(n, F, generator=g) > 0.4
        fut[~fmask] = float("nan")
    wp = cur + torch.arange(1, W + 1, dtype=torch.float64).view(1, W, 1) * 3 * step.sign()
    width = 3 + torch.rand(n, W, generator=g) * 4
    dest = wp[:, -1] + torch.randn(n, 2, generator=g, dtype=torch.float64)
    if degenerate:
        dest[:3] = cur[:3, 0] + 0.3  # within 1 m of the origin
        past[2] = cur[2]  # ... and no displacement either: heading (1, 0)
    light = torch.stack([torch.tensor([0.0, 1.0, 2.0, 0.5, 1.5, 2.5, 3.7, -1.0])[
        torch.randint(0, 8, (n,), generator=g)], torch.rand(n, generator=g) * 60,
        torch.rand(n, generator=g) * 90, torch.rand(n, generator=g) * 40], 1).float()
    vtype = torch.randint(0, len(VEHICLE_TYPES), (n,), generator=g)

    def cast(t):
        return None if t is None else t.to(dtype)

    return dict(past_world=cast(past), past_mask=pmask, vtype=vtype, dest_world=dest.float(),
                waypoints_world=cast(wp), waypoint_width=width.float(), light_state=light,
                cfg=cfg, future_world=cast(fut), future_mask=fmask)


def _both(monkeypatch, seeds=(0,), **kwargs):
    """(kernel, torch) scenes of the same inputs and generator seeds."""
    def build(pure: bool, seed: int):
        with monkeypatch.context() as m:
            if pure:
                m.setenv(B.PURE_SCENE_ENV, "1")
            gen = torch.Generator().manual_seed(seed)
            return build_scene(generator=gen, **kwargs), gen.initial_seed(), torch.rand(
                1, generator=gen)

    out = []
    for seed in seeds:
        ker, tor = build(False, seed), build(True, seed)
        out.append((ker, tor))
    return out


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("future", ["none", "all", "partial"])
@pytest.mark.parametrize("masked_past", [False, True])
def test_kernel_scenes_are_the_torch_scenes_bit_for_bit(monkeypatch, count_kernel_calls, dtype,
                                                        future, masked_past):
    calls = count_kernel_calls(monkeypatch, "frames")
    for noise in (0.0, 2.0):
        cfg = SceneConfig(origin_noise_std=noise)
        kw = _inputs(3, dtype=dtype, masked_past=masked_past, future=future, cfg=cfg)
        for (ker, _, after_k), (tor, _, after_t) in _both(monkeypatch, (0, 5), **kw):
            _assert_same(ker, tor)
            assert torch.equal(after_k, after_t)  # the same draws from the generator
    assert len(calls) == 4  # the kernel ran (2 noise settings x 2 seeds)


@needs_kernel
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 60), future=st.sampled_from(
    ["none", "all", "partial"]), noise=st.sampled_from([0.0, 0.5]),
    edge_heading=st.booleans())
def test_kernel_scenes_equal_torch_scenes_on_random_inputs(seed, n, future, noise,
                                                           edge_heading):
    mp = pytest.MonkeyPatch()
    try:
        cfg = SceneConfig(origin_noise_std=noise, edge_heading=edge_heading, n_waypoints=7,
                          n_past=4, n_future=3)
        kw = _inputs(seed, n=n, future=future, cfg=cfg, degenerate=n > 3)
        (ker, _, a), (tor, _, b) = _both(mp, (seed,), **kw)[0]
        _assert_same(ker, tor)
        assert torch.equal(a, b)
    finally:
        mp.undo()


@needs_kernel
def test_replica_groups_draw_their_own_noise_as_the_torch_path(monkeypatch):
    kw = _inputs(11, n=30, cfg=SceneConfig(origin_noise_std=1.0))
    batch = torch.repeat_interleave(torch.arange(3), torch.tensor([10, 12, 8]))

    def build(pure: bool):
        gens = [torch.Generator().manual_seed(s) for s in (1, 2, 3)]
        groups = [(gens[0], 0, 10), (gens[1], 10, 22), (gens[2], 22, 30)]
        with monkeypatch.context() as m:
            if pure:
                m.setenv(B.PURE_SCENE_ENV, "1")
            return build_scene(generator=groups, batch=batch, **kw)

    _assert_same(build(False), build(True))


@pytest.mark.parametrize("field", ["past_world", "future_world", "waypoints_world",
                                   "waypoint_width", "dest_world", "light_state"])
def test_non_finite_inputs_raise_the_torch_error_and_draw_nothing(monkeypatch, field):
    kw = _inputs(4, n=12, future="all", cfg=SceneConfig(origin_noise_std=1.0))
    bad = kw[field].clone()
    bad.view(-1)[-1] = float("inf")  # the last agent's last value: never a masked one
    kw[field] = bad
    messages = []
    for pure in (False, True):
        gen = torch.Generator().manual_seed(0)
        with monkeypatch.context() as m:
            if pure:
                m.setenv(B.PURE_SCENE_ENV, "1")
            with pytest.raises(ValueError, match="NaN or inf") as err:
                build_scene(generator=gen, **kw)
        messages.append(str(err.value))
        assert torch.equal(torch.rand(3, generator=gen),
                           torch.rand(3, generator=torch.Generator().manual_seed(0)))
    assert messages[0] == messages[1] and field in messages[0]


def test_kernel_does_not_apply_where_the_torch_path_must_run():
    kw = _inputs(1, n=5, future="all")
    cfg = kw["cfg"]
    args = [kw["past_world"], kw["past_mask"], kw["future_world"], kw["future_mask"]
            if kw["future_mask"] is not None else torch.ones(5, cfg.n_future, dtype=torch.bool),
            kw["waypoints_world"], kw["waypoint_width"].double(), kw["dest_world"].double(),
            kw["light_state"].double(), kw["vtype"]]
    applies = B.frame_kernel_applies(cfg.layout, *args)
    assert applies == (K is not None)
    # gradients through the points, mixed point dtypes: the torch ops
    grad = [args[0].clone().requires_grad_(True)] + args[1:]
    assert not B.frame_kernel_applies(cfg.layout, *grad)
    mixed = args[:4] + [args[4].double()] + args[5:]
    assert not B.frame_kernel_applies(cfg.layout, *mixed)


@needs_kernel
def test_empty_scene_and_env_switch(monkeypatch):
    kw = _inputs(2, n=1, future="none", degenerate=False)
    empty = {k: (v[:0] if isinstance(v, torch.Tensor) else v) for k, v in kw.items()}
    data = build_scene(**empty)
    assert data.num_nodes == 0 and data.ctx.shape == (0, kw["cfg"].layout.ctx_dim)
    monkeypatch.setenv(B.PURE_SCENE_ENV, "1")
    assert not B.frame_kernel_applies(kw["cfg"].layout, kw["past_world"], kw["past_mask"],
                                      None, torch.zeros(1, 10, dtype=torch.bool),
                                      kw["waypoints_world"], kw["waypoint_width"].double(),
                                      kw["dest_world"].double(), kw["light_state"].double(),
                                      kw["vtype"])
    np.testing.assert_array_equal(build_scene(**kw).past.numpy(),
                                  build_scene(**kw).past.numpy())


def _routes(seed: int, n_rows: int = 12):
    """Ragged routes of 1 m points with repeated points (exact distance ties), a one-point
    route and a U-turn, as RouteArrays."""
    from lasil_pyg.scene.gathers import RouteArrays

    g = torch.Generator().manual_seed(seed)
    parts, lengths = [], []
    for r in range(n_rows):
        m = 1 if r == 0 else int(torch.randint(2, 60, (1,), generator=g))
        heading = torch.rand(1, generator=g) * 6.3
        step = torch.cat([heading.cos(), heading.sin()])
        pts = torch.cumsum(step.expand(m, 2).clone(), 0) + torch.rand(2, generator=g) * 100
        if r == 1 and m > 4:
            pts[m // 2:] = pts[: m - m // 2].flip(0)  # a U-turn: back along itself
        if r == 2 and m > 3:
            pts[1] = pts[2]  # a repeated point: two candidates at the same distance
        parts.append(pts.float())
        lengths.append(m)
    length = torch.tensor(lengths)
    start = torch.cumsum(length, 0) - length
    xy = torch.cat(parts)
    return RouteArrays(xy.contiguous(), torch.full((len(xy),), 3.5), torch.zeros(len(xy),
                       dtype=torch.long), start, length)


@needs_kernel
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 80), window=st.sampled_from([0, 3, 20]),
       route_ds=st.sampled_from([1.0, 0.7, 2.5]), special=st.booleans())
def test_compiled_advance_is_the_torch_advance(seed, n, window, route_ds, special):
    """RouteArrays.advance in the kernel equals its torch ops: progress at and past route
    ends, positions on repeated points (ties), far away, NaN positions and distances."""
    from lasil_pyg.scene import gathers

    routes = _routes(seed)
    g = torch.Generator().manual_seed(seed + 1)
    rows = torch.randint(0, len(routes.length), (n,), generator=g)
    prog = (torch.rand(n, generator=g) * (routes.length[rows] + 3).float()).long()
    here = routes.point_at(rows, prog)
    pos = here + torch.randn(n, 2, generator=g) * torch.tensor([0.5, 3.0])[
        torch.randint(0, 2, (n,), generator=g)].unsqueeze(1)
    moved = torch.rand(n, generator=g) * 6
    if special:
        pos[0] = float("nan")
        moved[-1] = float("nan")
        moved[n // 2] = float("inf")
        pos[n // 3] = routes.xy[routes.start[2] + 1]  # on a repeated point
    got = routes.advance(rows, prog, pos, moved, route_ds, window)
    mp = pytest.MonkeyPatch()
    try:
        mp.setenv(gathers.PURE_SCENE_ENV, "1")
        assert None is routes._advance_kernel(rows, prog, pos, moved)
        want = routes.advance(rows, prog, pos, moved, route_ds, window)
    finally:
        mp.undo()
    assert None is not routes._advance_kernel(rows, prog, pos, moved)
    assert got.dtype == want.dtype == torch.long
    assert torch.equal(got, want)


def test_advance_falls_back_to_torch_where_the_kernel_does_not_apply():
    routes = _routes(0)
    rows, prog = torch.tensor([3, 4]), torch.tensor([1, 2])
    pos, moved = routes.point_at(rows, prog), torch.tensor([1.0, 2.0])
    assert None is routes._advance_kernel(rows, prog, pos.double(), moved)
    assert None is routes._advance_kernel(rows.int(), prog, pos, moved)
    with torch.enable_grad():
        assert None is routes._advance_kernel(rows, prog, pos.requires_grad_(True), moved)


@needs_kernel
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 50), stride=st.integers(1, 4),
       n_wp=st.integers(1, 12), back=st.integers(0, 8), ahead=st.integers(0, 70))
def test_compiled_route_gathers_are_the_torch_gathers(seed, n, stride, n_wp, back, ahead):
    """RouteArrays.points / waypoints in the kernel: the same points, widths and edges as the
    torch gathers, offsets before the start and past the end of a route included."""
    from lasil_pyg.scene import gathers

    routes = _routes(seed)
    g = torch.Generator().manual_seed(seed)
    routes.width = torch.rand(len(routes.xy), generator=g) * 5
    routes.edge = torch.randint(-1, 40, (len(routes.xy),), generator=g)
    rows = torch.randint(0, len(routes.length), (n,), generator=g)
    prog = (torch.rand(n, generator=g) * (routes.length[rows] + 5).float()).long()
    k = torch.arange(-back, ahead + 1) * stride
    got = routes.points(rows, prog, k), routes.waypoints(rows, prog, n_wp, stride)
    mp = pytest.MonkeyPatch()
    try:
        mp.setenv(gathers.PURE_SCENE_ENV, "1")
        assert None is routes._gather_kernel(rows, prog, k)
        want = routes.points(rows, prog, k), routes.waypoints(rows, prog, n_wp, stride)
    finally:
        mp.undo()
    assert None is not routes._gather_kernel(rows, prog, k)
    for a, b in zip(got[0] + got[1], want[0] + want[1]):
        assert a.shape == b.shape and a.dtype == b.dtype
        assert torch.equal(_bits(a), _bits(b))


def test_route_gathers_fall_back_to_torch_for_other_dtypes():
    routes = _routes(1)
    rows, prog, k = torch.tensor([3]), torch.tensor([2]), torch.arange(3)
    other = type(routes)(routes.xy.double(), routes.width, routes.edge, routes.start,
                         routes.length)
    assert None is other._gather_kernel(rows, prog, k)
    xy, width = other.points(rows, prog, k)
    assert xy.dtype == torch.float64 and torch.equal(xy.float(), routes.points(rows, prog, k)[0])
    int_edges = type(routes)(routes.xy, routes.width, routes.edge.int(), routes.start,
                             routes.length)
    assert None is int_edges._gather_kernel(rows, prog, k)


@needs_kernel
def test_kernel_refuses_indices_outside_the_routes():
    """The C functions check every index they would read (an error, not a stray read)."""
    routes = _routes(2)
    rows, prog = torch.tensor([len(routes.length)]), torch.tensor([0])  # one row too far
    pos, moved = torch.zeros(1, 2), torch.ones(1)
    arrays = [routes.xy.numpy(), routes.start.numpy(), routes.length.numpy()]
    with pytest.raises(ValueError, match="rows"):
        K.advance(*arrays, rows.numpy(), prog.numpy(), pos.numpy(), moved.numpy(),
                          1.0, 3, torch.empty(1, dtype=torch.long).numpy())
    with pytest.raises(ValueError, match="prog"):
        K.advance(*arrays, torch.tensor([1]).numpy(), torch.tensor([-1]).numpy(),
                          pos.numpy(), moved.numpy(), 1.0, 3,
                          torch.empty(1, dtype=torch.long).numpy())
    k = torch.arange(3)
    with pytest.raises(ValueError, match="route_points"):
        K.route_points(routes.xy.numpy(), routes.width.numpy(), routes.edge.numpy(),
                               routes.start.numpy(), routes.length.numpy(), rows.numpy(),
                               prog.numpy(), k.numpy(), torch.empty(1, 3, 2).numpy(),
                               torch.empty(1, 3).numpy(), None)
    with pytest.raises(ValueError, match="float"):  # a float64 buffer where float32 is due
        K.advance(routes.xy.double().numpy(), *arrays[1:], torch.tensor([1]).numpy(),
                          prog.numpy(), pos.numpy(), moved.numpy(), 1.0, 3,
                          torch.empty(1, dtype=torch.long).numpy())


def _kernel_and_torch(monkeypatch, count, name: str | None, run):
    """``(got, want, calls)``: ``run()`` with the compiled module (the calls of its ``name``,
    None: of all its functions, in ``calls``; ``count``: the ``count_kernel_calls`` fixture),
    then with LASIL_PYG_PURE_SCENE=1 (the torch ops)."""
    with monkeypatch.context() as m:
        calls = count(m) if name is None else count(m, name)
        got = run()
    with monkeypatch.context() as m:
        m.setenv(B.PURE_SCENE_ENV, "1")
        want = run()
    return got, want, calls


def _assert_rollouts_equal(got, want) -> None:
    """Every Rollout field byte for byte, and the counters."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        for f in ("pos", "active", "removal_step", "removal_code", "entry_step", "stuck",
                  "offroad", "cross_track"):
            a, b = np.asarray(getattr(g, f)), np.asarray(getattr(w, f))
            assert a.dtype == b.dtype and a.shape == b.shape, f
            assert np.array_equal(a.view(np.uint8), b.view(np.uint8)), f
        assert g.counters == w.counters


class _HalfStopped:
    """Constant velocity for odd vehicles, standing still for even ones (they get stuck)."""

    postprocess = True

    def plan(self, obs):
        from lasil_pyg.sim.policies import ConstantVelocityPolicy

        cv = ConstantVelocityPolicy().plan(obs)
        hold = (obs.agents % 2 == 0)[:, None, None]
        return torch.where(hold, obs.past_world[:, -1:, :].expand_as(cv), cv)


@needs_kernel
@pytest.mark.parametrize("replicas", [1, 3])
def test_compiled_bookkeeping_rollouts_are_the_torch_rollouts(monkeypatch, count_kernel_calls,
                                                             replicas):
    """Whole rollouts with the compiled move bookkeeping (and the other kernels) equal the
    torch ops' on every Rollout field, stuck vehicles and counters included."""
    from lasil_pyg.data.toy import make_toy_period
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    period, road = make_toy_period(n_vehicles=30, n_total_steps=260, seed=5)
    cfg = SimConfig(stuck_after_s=20.0, goal_threshold=-1.0)
    def run():
        return Simulator(period, road, _HalfStopped(), cfg).run_replicas(
            5, 200, list(range(replicas)))

    got, want, calls = _kernel_and_torch(monkeypatch, count_kernel_calls, "bookkeep", run)
    assert calls and gathers.norm2_rounding() is not None
    _assert_rollouts_equal(got, want)
    for g in got:
        assert g.counters["stuck"] > 0 and g.stuck.any()


@needs_kernel
def test_norm_probe_picks_the_rounding_torch_uses():
    fused = scene_kernel_module._probe_norm2(K)
    assert fused is not None and gathers.norm2_rounding() == fused
    xy = torch.randn(333, 2) * 50
    out = torch.empty(333)
    K.norm2(xy.numpy(), out.numpy(), fused)
    assert torch.equal(out.view(torch.int32), xy.norm(dim=1).view(torch.int32))


@needs_kernel
def test_bookkeep_outputs_are_the_torch_ops_bit_for_bit():
    """The kernel's distance moved, standing-still times, stuck flags and shifted history
    against the torch ops of Simulator._move on random states."""

    g = torch.Generator().manual_seed(9)
    v, p, n, dt = 50, 10, 31, 0.4
    hist = torch.randn(v, p, 2, generator=g) * 100
    mask = torch.rand(v, p, generator=g) > 0.3
    still = (torch.rand(v, generator=g) * 70).float()
    idx = torch.sort(torch.randperm(v, generator=g)[:n])[0]
    cur = hist[idx, -1].clone()
    step = torch.randn(n, 2, generator=g) * torch.logspace(-4, 1, n).unsqueeze(1)
    new = cur + step
    fused = gathers.norm2_rounding()
    h, m, s_, any_ = hist.clone(), mask.clone(), still.clone(), torch.zeros(v, dtype=torch.bool)
    moved, stuck = torch.empty(n), torch.empty(n, dtype=torch.bool)
    K.bookkeep(idx.numpy(), new.numpy(), cur.numpy(), h.numpy(), m.numpy(),
                       s_.numpy(), any_.numpy(), moved.numpy(), stuck.numpy(), dt, 0.1,
                       60.0 - 1e-6, fused)
    want_moved = (new - cur).norm(dim=1)
    speed = want_moved / dt
    want_still = torch.where(speed < 0.1, still[idx] + dt, torch.zeros_like(speed))
    want_stuck = want_still >= 60.0 - 1e-6
    assert torch.equal(moved.view(torch.int32), want_moved.view(torch.int32))
    assert torch.equal(s_[idx].view(torch.int32), want_still.view(torch.int32))
    assert torch.equal(stuck, want_stuck) and bool(want_stuck.any())
    assert torch.equal(any_, torch.zeros(v, dtype=torch.bool).index_fill_(0, idx[want_stuck],
                                                                          True))
    assert torch.equal(h[idx], torch.cat([hist[idx, 1:], new[:, None]], 1))
    assert torch.equal(m[idx], torch.cat([mask[idx, 1:], torch.ones(n, 1, dtype=torch.bool)],
                                         1))
    rest = torch.ones(v, dtype=torch.bool).index_fill_(0, idx, False)
    assert torch.equal(h[rest], hist[rest]) and torch.equal(s_[rest], still[rest])


@needs_kernel
@pytest.mark.parametrize("case", ["one", "episodes"])
@pytest.mark.parametrize("goal", [8.0, -1.0])
def test_compiled_arrival_rollouts_are_the_torch_rollouts(monkeypatch, count_kernel_calls, case,
                                                         goal):
    """Entries, records and exits by goal and by the end of the route through the compiled
    arrival equal the torch ops' on every Rollout field, for one episode and for episodes of
    two periods with their own clocks (per-slot entry steps)."""
    from dataclasses import replace

    from lasil_pyg.data.toy import make_toy_period
    from lasil_pyg.sim.policies import ConstantVelocityPolicy
    from lasil_pyg.sim.simulator import Episode, SimConfig, Simulator

    period, road = make_toy_period(n_vehicles=40, n_total_steps=300, seed=7)
    other = replace(period, period_id="other")
    episodes = ([Episode(period, 0, 250)] if case == "one" else
                [Episode(period, 0, 250), Episode(other, 37, 180, 1), Episode(period, 12, 90)])
    def run():
        return Simulator(period, road, ConstantVelocityPolicy(),
                         SimConfig(goal_threshold=goal)).run_episodes(episodes)

    got, want, calls = _kernel_and_torch(monkeypatch, count_kernel_calls, "arrive", run)
    assert len(calls) >= 250
    codes = set()
    _assert_rollouts_equal(got, want)
    for g in got:
        codes |= set(np.unique(g.removal_code).tolist())
    # exits by goal (a goal radius) or by the end of the route (none) happened
    assert (1 if goal > 0 else 2) in codes


@needs_kernel
@pytest.mark.parametrize("with_speed", [True, False])
def test_lqr_columns_are_the_torch_smoothing_bit_for_bit(monkeypatch, count_kernel_calls,
                                                         with_speed):
    """PlanPostprocessor.smooth with the compiled LQR input (initial_velocity's v0 and the
    stacked columns) = its torch ops: vehicles with and without a previous position, a
    first planned point on the current position (the norm's clamp), tiny and large steps."""
    from lasil_pyg.sim import postprocess as pp
    from lasil_pyg.sim_config import SimConfig

    g = torch.Generator().manual_seed(3)
    n, k = 257, 10
    cur = torch.randn(n, 2, generator=g) * 300
    prev = cur - torch.randn(n, 2, generator=g) * torch.logspace(-5, 1, n).unsqueeze(1)
    plan = cur[:, None] + torch.cumsum(torch.randn(n, k, 2, generator=g), 1)
    plan[:4, 0] = cur[:4]  # |first - current| = 0: the clamp
    has = torch.rand(n, generator=g) > 0.4
    speed = torch.rand(n, generator=g) * 15 if with_speed else None
    post = pp.PlanPostprocessor(SimConfig(), 0.4)
    out, calls = {}, {}
    for pure in ("1", "0"):
        with monkeypatch.context() as m:
            m.setenv(B.PURE_SCENE_ENV, pure)
            calls[pure] = count_kernel_calls(m, "lqr_columns")
            out[pure] = post.smooth(plan, cur, prev, has, speed)  # grad mode on, as in _move
    assert len(calls["1"]) == 0 and len(calls["0"]) == 1
    assert torch.equal(out["0"].view(torch.int32), out["1"].view(torch.int32))
    # an input requiring gradients: the torch ops (differentiable)
    cur.requires_grad_(True)
    with monkeypatch.context() as m:
        calls = count_kernel_calls(m, "lqr_columns")
        assert post.smooth(plan, cur, prev, has, speed).requires_grad and len(calls) == 0


# Every compiled function a CPU learned-policy step is meant to run, by the stage that
# calls it. A speed-up whose check declines inside the simulator (as the LQR input's did
# until 16532d0: its unit test ran under inference_mode, the simulator smooths outside it)
# shows up here as a missing name.
STEP_KERNELS = {
    "arrive": "entries and exits", "bookkeep": "move bookkeeping",
    "route_points": "waypoints and corridor", "advance": "route progress",
    "finite": "scene inputs check", "frames": "scene frames",
    "neighbours": "neighbour grid", "edge_attr": "edge features",
    "node_inputs": "network inputs", "signed_logs": "network inputs",
    "attention_logits": "EGAT attention", "attention_weights": "EGAT attention",
    "plan_world": "plan", "lqr_columns": "LQR input",
}


@needs_kernel
def test_a_learned_policy_rollout_runs_every_step_kernel(monkeypatch, count_kernel_calls):
    """A learned-policy rollout (route projection, LQR) calls each of :data:`STEP_KERNELS` at
    least once per step, and the compiled corridor projection too, and equals the torch
    ops' rollout (LASIL_PYG_PURE_SCENE=1) on every Rollout field."""
    from lasil_pyg.data.toy import make_toy_period
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import SceneConfig
    from lasil_pyg.sim import postprocess as pp
    from lasil_pyg.sim.policies import LearnedPolicy
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    period, road = make_toy_period(n_vehicles=20, n_total_steps=60, seed=2)
    cfg = SceneConfig()
    n_steps = 30

    def run():
        torch.manual_seed(0)
        pol = LearnedPolicy(GaussianPolicy(hidden=16), cfg)
        return [Simulator(period, road, pol, SimConfig(seed=1, memory_every=0), cfg).run(
            10, n_steps)]

    monkeypatch.delenv(pp.PURE_PROJECTION_ENV, raising=False)  # its variant too, where built
    projections = []
    if pp._KERNEL is not None:  # the corridor projection's own compiled module
        real = pp._KERNEL.project
        monkeypatch.setattr(pp._KERNEL, "project",
                            lambda *a: (projections.append(1), real(*a))[1], raising=False)
    got, want, calls = _kernel_and_torch(monkeypatch, count_kernel_calls, None, run)
    missing = {name: why for name, why in STEP_KERNELS.items() if calls.count(name) < n_steps}
    assert missing == {}, f"compiled functions not run every step: {missing}"
    assert pp._KERNEL is None or len(projections) >= 2 * n_steps  # both runs project
    _assert_rollouts_equal(got, want)
