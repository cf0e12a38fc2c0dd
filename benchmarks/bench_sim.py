"""Simulator step cost vs number of simultaneous vehicles, by stage, next to SUMO itself.

Run by hand (prints a table, writes a PNG and a JSON)::

    python benchmarks/bench_sim.py                      # default: a few minutes on 2 cores
    python benchmarks/bench_sim.py --agents 100 1000 --hidden 128 --steps 10 --no-sumo

What is measured, per (network, hidden, N):

* ``straight``: N vehicles on a long straight multi-lane road (analytic surface), the
  stand-in for the generated town (no SUMO needed);
* ``athens``: N vehicles placed on the lanes of the real Athens network
  (``../shared/data/athens/all.net.xml.gz``), projection on the real drivable surface
  (:class:`~lasil_pyg.roads.network.RoadNetwork`).

A freshly initialised :class:`~lasil_pyg.models.policy.GaussianPolicy` drives them with
the full post-processing (sampling, projection, LQR). Per-step wall time is split into the
simulator's stages (scene, neighbours, policy, projection, lqr, bookkeeping); the first
``--warmup`` steps are discarded. A linear fit ``ms/step = a + b N`` shows the scaling.
Process CPU time per step is reported next to wall time (on a shared machine wall time
includes waiting for a core; with one torch thread CPU time is the step's own cost), and the
stage table is given in both clocks (``stage_ms`` wall, ``stage_cpu_ms`` the main thread's
CPU time, summed by the same stage laps).

Projection: the simulator's default, ``'route'``: each vehicle's period route (here the
lane it was placed on, from 9 steps behind its start to the lane's end, 1 m points) gives its
corridor, exactly as in a run on prepared data; the run prints the mode and the corridor's
mean number of distinct centre-line points as a check that the corridors are real.

``--plans``: ``random`` hands the random-init network's plans to the simulator (many far
off-road points: the projection worst case); ``cv`` runs the same network (its cost is
counted) but hands on the constant-velocity extrapolation, which stays on the road like a
trained policy's plans (Athens only); ``trained`` (with ``--ckpt``) drives them with a
trained checkpoint's own policy, scene settings and plans (its hidden size; the protocol's
"trained policy", without the constant-velocity stand-in's extra cost).
``--compare-unfused`` also times EGATConv's PyG ``propagate``/``message`` path, the
pre-optimisation reference, in the same run.

SUMO: libsumo runs the Athens network with the real test-day demand (``routes15``) at
0.4 s steps for ``--sumo-seconds``; vehicle-steps per second of ``simulationStep`` wall time
and the mean number of simultaneous vehicles are reported, and compared with the learned
simulator's agent-steps per second at the closest N on the same network (wall and CPU time:
libsumo steps in this process, so the thread's CPU time is SUMO's own cost too).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from lasil_pyg.data.cache import PeriodData
from lasil_pyg.roads.schedule import LightSchedule
from lasil_pyg.sim.policies import ConstantVelocityPolicy, LearnedPolicy
from lasil_pyg.sim.simulator import STAGES, SimConfig, Simulator

ROOT = Path(__file__).resolve().parents[1]
ATHENS = ROOT.parent / "shared" / "data" / "athens"
N_HIST = 10


class BandSurface:
    """Analytic straight multi-lane road ``0 <= x <= length``, ``|y| <= width / 2``."""

    def __init__(self, length: float, width: float):
        self.length, self.width = length, width

    def project_to_road(self, p):
        out = np.array(p, dtype=np.float64)
        out[:, 0] = np.clip(out[:, 0], 0.0, self.length)
        out[:, 1] = np.clip(out[:, 1], -self.width / 2, self.width / 2)
        return out.astype(np.asarray(p).dtype)

    def distance_to_road(self, p):
        p = np.asarray(p, dtype=np.float64)
        return np.linalg.norm(p - self.project_to_road(p), axis=1)


def _resample(poly: np.ndarray, s0: float, s1: float, ds: float = 1.0) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.arange(s0, s1 + 1e-9, ds)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=1)


def make_period(hist: list[np.ndarray], routes: list[np.ndarray], n_total: int,
                speed: float, seed: int = 0) -> PeriodData:
    """A period whose vehicles are all present from step 0 (``hist`` [n_total, 2] each)."""
    rng = np.random.default_rng(seed)
    n = len(hist)
    pos = np.concatenate(hist).astype(np.float32)
    rlen = np.array([len(r) for r in routes])
    # route progress of each recorded point: nearest route point (routes start at the vehicle)
    prog = np.concatenate([np.argmin(((r[None, :, :] - h[:, None, :]) ** 2).sum(-1), axis=1)
                           for h, r in zip(hist, routes)])
    return PeriodData(
        period_id="bench", n_total_steps=n_total,
        track_id=np.arange(1, n + 1, dtype=np.int64),
        vtype=rng.integers(0, 6, n).astype(np.int8),
        first_step=np.zeros(n, np.int32), n_steps=np.full(n, n_total, np.int32),
        offset=(np.arange(n) * n_total).astype(np.int64), pos=pos,
        speed=np.full(len(pos), speed, np.float32), edge=np.zeros(len(pos), np.int32),
        prog=prog.astype(np.int32),
        route_offset=np.concatenate([[0], np.cumsum(rlen)]).astype(np.int64),
        route_xy=np.concatenate(routes).astype(np.float32),
        route_width=np.full(int(rlen.sum()), 3.2, np.float32),
        route_edge=np.zeros(int(rlen.sum()), np.int32),
        lights=LightSchedule(cycle=[90.0], green_start=[0.0], green_duration=[45.0]))


def straight_scenario(n: int, n_total: int, speed: float = 8.0, seed: int = 0):
    """N vehicles on a straight road: 20 m apart in lanes 3.5 m apart, 150 per lane."""
    rng = np.random.default_rng(seed)
    per_lane = 150
    lanes = math.ceil(n / per_lane)
    width = 3.5 * lanes
    lane = np.arange(n) % lanes
    slot = np.arange(n) // lanes
    x0 = 50.0 + 20.0 * slot + rng.uniform(-3, 3, n)
    y = (lane - (lanes - 1) / 2) * 3.5
    dx = speed * 0.4
    hist, routes = [], []
    horizon = n_total * dx + 200.0
    for i in range(n):
        xs = x0[i] + dx * (np.arange(n_total) - (N_HIST - 1))
        hist.append(np.stack([xs, np.full(n_total, y[i])], 1))
        rx = np.arange(xs[0], xs[0] + horizon, 1.0)
        routes.append(np.stack([rx, np.full(len(rx), y[i])], 1))
    length = float(x0.max() + horizon + 50)
    return make_period(hist, routes, n_total, speed, seed), BandSurface(length, width)


def athens_scenario(net, n: int, n_total: int, speed: float = 3.0, seed: int = 0):
    """N vehicles on random Athens lanes (>= 60 m long), driving along the lane."""
    rng = np.random.default_rng(seed)
    normal = np.flatnonzero((np.asarray(net.lane_edge) >= 0)
                            & (np.asarray(net.lane_length) >= 60.0))
    w = np.asarray(net.lane_length)[normal]
    lanes = rng.choice(normal, size=n, p=w / w.sum())
    dx = speed * 0.4
    back = dx * (N_HIST - 1)
    hist, routes = [], []
    for li in lanes:
        shape = np.asarray(net.lane_shape[li], dtype=np.float64)
        length = float(np.linalg.norm(np.diff(shape, axis=0), axis=1).sum())
        s0 = rng.uniform(back + 1.0, max(back + 2.0, length - 45.0))
        s = s0 + dx * (np.arange(n_total) - (N_HIST - 1))
        s = np.minimum(s, length)
        seg = np.linalg.norm(np.diff(shape, axis=0), axis=1)
        cs = np.concatenate([[0.0], np.cumsum(seg)])
        hist.append(np.stack([np.interp(s, cs, shape[:, 0]), np.interp(s, cs, shape[:, 1])], 1))
        routes.append(_resample(shape, s0 - back, length))
    return make_period(hist, routes, n_total, speed, seed), net


class CVPlanLearnedPolicy(LearnedPolicy):
    """The learned policy's full cost (scene, network, sampling), but the plan it hands to
    the simulator is the constant-velocity extrapolation: plans that stay on the road, as
    a trained policy's do, so projection costs what it costs in practice (a random-init
    network plans many far-off-road points: the worst case)."""

    def plan(self, obs):
        super().plan(obs)
        return ConstantVelocityPolicy(self.policy.layout.n_future, obs.dt).plan(obs)


def set_fused(module: torch.nn.Module, fused: bool) -> None:
    """Switch every EGATConv between the fused aggregation and PyG's propagate/message."""
    from lasil_pyg.models.egat import EGATConv

    for m in module.modules():
        if isinstance(m, EGATConv):
            m.fused = fused


def trained_policy(ckpt: str):
    """(network, scene config, hidden) of a trained checkpoint (loaded with weights_only)."""
    from lasil_pyg.checkpoints import load_policy_module

    module = load_policy_module(ckpt)
    return module.policy, module.scene_cfg, int(module.hparams["hidden"])


def bench_one(period, surface, hidden: int, steps: int, warmup: int, seed: int = 0,
              plans: str = "random", fused: bool = True, ckpt: str | None = None) -> dict:
    from lasil_pyg.models.policy import GaussianPolicy
    from lasil_pyg.scene import SceneConfig

    torch.manual_seed(seed)
    if plans == "trained":
        net, scfg, hidden = trained_policy(ckpt)
    else:
        scfg = SceneConfig()
        net = GaussianPolicy(hidden=hidden)
    set_fused(net, fused)
    cls = CVPlanLearnedPolicy if plans == "cv" else LearnedPolicy
    pol = cls(net, scfg)
    cfg = SimConfig(memory_every=0, goal_threshold=-1.0, seed=seed)  # nobody exits by goal
    sim = Simulator(period, surface, pol, cfg, scfg)
    # warm-up run (allocator, first-call overheads), then the measured run
    sim.run(N_HIST - 1, warmup)
    t0, c0 = time.perf_counter(), time.process_time()
    ro = sim.run(N_HIST - 1, steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    agents = ro.counters["agent_steps"] / max(steps, 1)
    stage_ms = {k: 1e3 * v / steps for k, v in ro.timings.items()}
    stage_cpu_ms = {k: 1e3 * v / steps for k, v in ro.cpu_timings.items()}
    centre, _ = sim.corridor(torch.arange(len(sim.veh_np)))
    distinct = 1 + ((centre[:, 1:] - centre[:, :-1]).abs().sum(-1) > 0).sum(1).double()
    return {"hidden": hidden, "n": int(period.n_vehicles), "mean_active": agents,
            "plans": plans, "fused": fused,
            "ms_per_step": 1e3 * wall / steps, "cpu_ms_per_step": 1e3 * cpu / steps,
            "stage_ms": stage_ms, "stage_cpu_ms": stage_cpu_ms,
            "projection": cfg.projection if cfg.project else "off",
            "corridor_points": int(centre.shape[1]),
            "corridor_distinct_mean": float(distinct.mean()),
            "agent_steps_per_s": ro.counters["agent_steps"] / wall,
            "agent_steps_per_cpu_s": ro.counters["agent_steps"] / max(cpu, 1e-9),
            "nan_guard": ro.counters["nan_guard"], "offroad": ro.counters["offroad"]}


def bench_sumo(seconds: float, period_routes: str = "routes15.rou.xml.gz") -> dict:
    import libsumo

    net = ATHENS / "all.net.xml.gz"
    args = ["sumo", "-n", str(net), "-r", str(ATHENS / period_routes), "-a",
            str(ATHENS / "vtypes.add.xml"), "--step-length", "0.4", "--begin", "0",
            "--end", str(seconds + 1), "--no-step-log", "true", "--no-warnings", "true",
            "--time-to-teleport", "300", "--collision.action", "none"]
    t0 = time.perf_counter()
    libsumo.start(args)
    load_s = time.perf_counter() - t0
    n_steps = int(round(seconds / 0.4))
    veh_steps, step_wall, step_cpu, counts = 0, 0.0, 0.0, []
    inserted = arrived = teleports = 0
    for _ in range(n_steps):
        t, c = time.perf_counter(), time.thread_time()
        libsumo.simulationStep()
        step_wall += time.perf_counter() - t
        step_cpu += time.thread_time() - c
        c = libsumo.vehicle.getIDCount()
        veh_steps += c
        counts.append(c)
        inserted += libsumo.simulation.getDepartedNumber()
        arrived += libsumo.simulation.getArrivedNumber()
        teleports += libsumo.simulation.getStartingTeleportNumber()
    pending = libsumo.simulation.getMinExpectedNumber() - libsumo.vehicle.getIDCount()
    libsumo.close()
    return {"seconds": seconds, "steps": n_steps, "load_s": load_s, "step_wall_s": step_wall,
            "step_cpu_s": step_cpu, "vehicle_steps": veh_steps,
            "vehicle_steps_per_s": veh_steps / step_wall,
            "vehicle_steps_per_cpu_s": veh_steps / max(step_cpu, 1e-9),
            "cpu_ms_per_step": 1e3 * step_cpu / n_steps,
            "mean_vehicles": float(np.mean(counts)), "max_vehicles": int(np.max(counts)),
            "ms_per_step": 1e3 * step_wall / n_steps, "inserted": inserted, "arrived": arrived,
            "teleports": teleports, "pending_insertion": int(pending)}


def _key(r: dict) -> tuple:
    return (r["network"], r["hidden"], r["plans"]) + (() if r["fused"] else ("unfused",))


def linear_fit(ns, ms) -> dict:
    ns, ms = np.asarray(ns, float), np.asarray(ms, float)
    b, a = np.polyfit(ns, ms, 1)
    pred = a + b * ns
    r2 = 1 - ((ms - pred) ** 2).sum() / max(((ms - ms.mean()) ** 2).sum(), 1e-12)
    mid = len(ms) // 2
    return {"intercept_ms": a, "ms_per_agent": b, "r2": r2,
            "per_agent_ms_largest_vs_mid": (ms[-1] / ns[-1]) / (ms[mid] / ns[mid])}


def plot(results: list[dict], path: Path, sumo: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axes[0]
    for key in sorted({_key(r) for r in results}):
        rs = sorted((r for r in results if _key(r) == key), key=lambda r: r["n"])
        ax.plot([r["mean_active"] for r in rs], [r["ms_per_step"] for r in rs],
                "o-" if len(key) == 3 else "x--",
                label=f"{key[0]}, hidden {key[1]}, {' '.join(key[2:])} plans")
    if sumo:
        ax.plot([sumo["mean_vehicles"]], [sumo["ms_per_step"]], "k*", ms=12,
                label="SUMO (libsumo), Athens routes15")
    ax.axhline(20.0, color="grey", ls=":", lw=1)
    ax.set_xlabel("simultaneous vehicles")
    ax.set_ylabel("wall ms per 0.4 s step")
    ax.set_title("learned simulator step cost (CPU)")
    ax.legend(fontsize=8)
    ax = axes[1]
    sel = [r for r in results if r["network"] == results[-1]["network"] and r["fused"]
           and r["plans"] == results[-1]["plans"]
           and r["hidden"] == min(x["hidden"] for x in results)]
    sel.sort(key=lambda r: r["n"])
    bottom = np.zeros(len(sel))
    xs = np.arange(len(sel))
    for st in STAGES:
        v = np.array([r["stage_ms"][st] for r in sel])
        ax.bar(xs, v, bottom=bottom, label=st)
        bottom += v
    ax.set_xticks(xs, [str(r["n"]) for r in sel])
    ax.set_xlabel("vehicles")
    ax.set_ylabel("ms per step")
    ax.set_title(f"stages: {sel[0]['network']}, hidden {sel[0]['hidden']}, "
                 f"{sel[0]['plans']} plans" if sel else "")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _rounds(args, net, n_total: int, first: dict, sumo: dict) -> list[dict]:
    """``args.repeats`` rounds of the learned simulator (``first``'s configuration) and SUMO,
    in turn (the first round is the main run's); prints each and the median / range of the
    SUMO / learned agent-steps/s ratio."""
    period, surface = athens_scenario(net, first["n"], n_total)
    rounds = [{"learned": first["agent_steps_per_s"], "sumo": sumo["vehicle_steps_per_s"]}]
    for k in range(1, args.repeats):
        r = bench_one(period, surface, first["hidden"], args.steps, args.warmup,
                      plans=first["plans"], fused=first["fused"], ckpt=args.ckpt)
        s = bench_sumo(args.sumo_seconds)
        rounds.append({"learned": r["agent_steps_per_s"], "sumo": s["vehicle_steps_per_s"]})
        print(f"  round {k + 1}/{args.repeats}: learned {r['ms_per_step']:.1f} ms/step "
              f"({r['agent_steps_per_s']:.0f} agent-steps/s), SUMO {s['ms_per_step']:.2f} "
              f"ms/step ({s['vehicle_steps_per_s']:.0f}): SUMO/learned = "
              f"{s['vehicle_steps_per_s'] / r['agent_steps_per_s']:.2f}", flush=True)
    q = [x["sumo"] / x["learned"] for x in rounds]
    print(f"  SUMO/learned over {len(q)} rounds: median {np.median(q):.2f} (range "
          f"{min(q):.2f}-{max(q):.2f}; < 1: the learned simulator is faster)")
    return rounds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[100, 500, 1000, 2000, 5000])
    ap.add_argument("--hidden", type=int, nargs="+", default=[128, 512])
    ap.add_argument("--networks", nargs="+", default=["straight", "athens"])
    ap.add_argument("--steps", type=int, default=10, help="measured steps per configuration")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--sumo-seconds", type=float, default=300.0)
    ap.add_argument("--no-sumo", action="store_true")
    ap.add_argument("--ckpt", default=None,
                    help="a trained checkpoint (lasil-pyg fit / demo): adds --plans trained")
    ap.add_argument("--plans", nargs="+", choices=["random", "cv", "trained"],
                    default=["random", "cv"],
                    help="'random': the random-init network's own (often far off-road) plans, "
                         "the projection worst case; 'cv': the network still runs but hands "
                         "on-road constant-velocity plans to the simulator (athens only)")
    ap.add_argument("--compare-unfused", action="store_true",
                    help="also time EGATConv's unfused PyG propagate/message path (the "
                         "pre-optimisation reference) in the same run")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: on a shared 2-core machine more threads "
                         "mostly spin against other processes); 0 keeps torch's default")
    ap.add_argument("--repeats", type=int, default=1,
                    help="rounds of (the learned simulator at the N closest to SUMO's, SUMO) "
                         "after the first, in turn: each round's ratio, then their median and "
                         "range (one round moves by 10-50%% with this machine's load)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args()
    if "trained" in args.plans and not args.ckpt:
        ap.error("--plans trained needs --ckpt")
    if args.ckpt and "trained" not in args.plans:
        args.plans.append("trained")
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_total = N_HIST + max(args.steps, args.warmup) + 12
    results = []
    net = None
    for network in args.networks:
        if network == "athens":
            from lasil_pyg.roads.network import RoadNetwork

            if not (ATHENS / "all.net.xml.gz").is_file():
                print(f"skip athens: {ATHENS} not found")
                continue
            t0 = time.perf_counter()
            net = RoadNetwork.load(ATHENS / "all.net.xml.gz")
            net.project_to_road(np.zeros((1, 2)))  # build the surface index once
            print(f"athens network loaded in {time.perf_counter() - t0:.1f} s")
        for n in args.agents:
            if network == "straight":
                period, surface = straight_scenario(n, n_total)
            else:
                period, surface = athens_scenario(net, n, n_total)
            for hidden in args.hidden:
                for plans in args.plans:
                    if plans == "cv" and network != "athens":
                        continue  # the straight road's projection is a clip either way
                    if plans == "trained" and hidden != args.hidden[0]:
                        continue  # the checkpoint's own size: once
                    for fused in ([True, False] if args.compare_unfused else [True]):
                        r = bench_one(period, surface, hidden, args.steps, args.warmup,
                                      plans=plans, fused=fused, ckpt=args.ckpt)
                        r["network"] = network
                        results.append(r)
                        st = " ".join(f"{k}={v:.1f}" for k, v in r["stage_ms"].items())
                        sc = " ".join(f"{k}={v:.1f}" for k, v in r["stage_cpu_ms"].items())
                        tag = f"{plans}{'' if fused else ',unfused'}"
                        print(f"{network:8s} hidden={hidden:4d} plans={tag:14s} N={n:5d} "
                              f"active={r['mean_active']:7.1f} {r['ms_per_step']:8.1f} ms/step "
                              f"(cpu {r['cpu_ms_per_step']:7.1f}) "
                              f"{r['agent_steps_per_s']:9.0f} agent-steps/s "
                              f"({r['agent_steps_per_cpu_s']:.0f} per cpu-s) | wall: {st} | "
                              f"cpu: {sc} | projection {r['projection']}, corridor "
                              f"{r['corridor_distinct_mean']:.1f}/{r['corridor_points']} "
                              f"distinct points", flush=True)
    fits = {}
    for key in sorted({_key(r) for r in results}):
        rs = sorted((r for r in results if _key(r) == key), key=lambda r: r["n"])
        if len(rs) >= 2:
            for clock, col in (("wall", "ms_per_step"), ("cpu", "cpu_ms_per_step")):
                f = linear_fit([r["mean_active"] for r in rs], [r[col] for r in rs])
                fits["/".join(map(str, key)) + ("" if clock == "wall" else "/cpu")] = f
                print(f"linear fit {'/'.join(map(str, key))} ({clock}): "
                      f"{f['intercept_ms']:.2f} ms + {1e3 * f['ms_per_agent']:.2f} us/agent, "
                      f"R^2 = {f['r2']:.4f}, per-agent cost largest/mid N = "
                      f"{f['per_agent_ms_largest_vs_mid']:.2f}")
    sumo = None
    if not args.no_sumo and (ATHENS / "routes15.rou.xml.gz").is_file():
        sumo = bench_sumo(args.sumo_seconds)
        print(f"SUMO libsumo Athens routes15, {args.sumo_seconds:.0f} s at 0.4 s: "
              f"{sumo['vehicle_steps_per_s']:.0f} vehicle-steps/s "
              f"({sumo['vehicle_steps_per_cpu_s']:.0f} per cpu-s), {sumo['ms_per_step']:.2f} "
              f"ms/step (cpu {sumo['cpu_ms_per_step']:.2f}), mean {sumo['mean_vehicles']:.0f} "
              f"(max {sumo['max_vehicles']}) vehicles, "
              f"inserted {sumo['inserted']}, arrived {sumo['arrived']}, teleports "
              f"{sumo['teleports']}, waiting for insertion {sumo['pending_insertion']} "
              f"(load {sumo['load_s']:.1f} s)")
        for hidden in sorted({r["hidden"] for r in results}):
            for plans in args.plans:
                cands = [r for r in results if r["network"] == "athens" and r["fused"]
                         and r["hidden"] == hidden and r["plans"] == plans]
                if not cands:
                    continue
                r = min(cands, key=lambda r: abs(r["mean_active"] - sumo["mean_vehicles"]))
                ratio = sumo["vehicle_steps_per_s"] / r["agent_steps_per_s"]
                ratio_cpu = sumo["vehicle_steps_per_cpu_s"] / r["agent_steps_per_cpu_s"]
                print(f"  vs learned (athens, hidden {hidden}, plans {plans}, N={r['n']}): "
                      f"{r['agent_steps_per_s']:.0f} agent-steps/s -> SUMO/learned = "
                      f"{ratio:.2f} ({'SUMO' if ratio > 1 else 'learned'} faster); "
                      f"by CPU time {ratio_cpu:.2f}")
                sumo[f"ratio_sumo_over_learned_h{hidden}_{plans}"] = ratio
                sumo[f"cpu_ratio_sumo_over_learned_h{hidden}_{plans}"] = ratio_cpu
                if args.repeats > 1:
                    sumo[f"rounds_h{hidden}_{plans}"] = _rounds(args, net, n_total, r, sumo)
    plot(results, out / "bench_sim.png", sumo)
    (out / "bench_sim.json").write_text(json.dumps(
        {"results": results, "fits": fits, "sumo": sumo,
         "torch_threads": torch.get_num_threads()}, indent=1))
    print(f"wrote {out / 'bench_sim.png'} and {out / 'bench_sim.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
