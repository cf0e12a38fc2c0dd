"""The ninth stop's A/B runs, each alternated in one process on the demo's learned long-term
rollouts (one seed, the test periods as episodes of one simulator state).

Runs against the code of its stop, whose modules each held a handle on the compiled module;
the eleventh stop replaced them by one accessor (``lasil_pyg.scene.kernel``): re-run it at
``git checkout 78df679``.

``lights``: ``LIGHT_TABLE_BUDGET_MB = 0`` (the per-step ``light_state`` call) against the
default budget (the run's light table): wall time in ``Simulator._light_of`` per step and
the table's build time (``ab_lights.log``).
``scene``: build_scene's torch ops against the compiled frame kernel: wall time in
``Observation.scene`` per step, neighbour search included (``ab_scene.log``; run before the
progress kernel, with ``LASIL_PYG_PURE_SCENE=1`` as the switch, which now switches both).
``progress``: ``RouteArrays.advance``'s torch ops against the compiled rule: wall time in
``Simulator._update_progress`` per step (``ab_progress.log``; run before the gathers kernel,
so the scene's waypoints are torch gathers in both variants).
``gathers``: ``RouteArrays.points`` / ``waypoints`` (the waypoints of the observation, the
projection's corridor) as torch gathers against the compiled ones: wall time in
``Simulator.waypoints`` + ``Simulator.corridor`` per step (``ab_gathers.log``).
``bookkeeping``: the move bookkeeping (history shift, distance moved, standing-still time,
stuck flags) as torch ops against the compiled one: the rollouts' ``bookkeeping`` stage per
step (``ab_bookkeeping.log``; before the arrival kernel).
``arrive``: the arrival at a step (entries, record, exits by goal or route end) as torch ops
against the compiled one (the move bookkeeping compiled in both): the ``bookkeeping`` stage
per step (``ab_arrive.log``).
Both print the rollouts' thread CPU time per step and whether the positions are
bit-identical.

Usage: ``python ab_stop9.py WHAT CACHE CKPT [--reps 3]`` (``WHAT``: one of the above;
``CACHE`` = the demo's ``cache/town``, ``CKPT`` = ``runs/demo_lasil/checkpoints/last.ckpt``).
"""

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from lasil_pyg import evaluate as ev
from lasil_pyg.data.cache import Cache
from lasil_pyg.roads.network import RoadNetwork
from lasil_pyg.scene import build as build_mod
from lasil_pyg.scene import gathers
from lasil_pyg.sim import policies
from lasil_pyg.sim import simulator as sim_mod


def timed(owner, name: str, acc: list) -> None:
    """Wrap ``owner.name`` so that its wall time adds up in ``acc[0]``."""
    fn = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.perf_counter() - t0

    setattr(owner, name, wrapper)


def set_lights(variant: str) -> None:
    sim_mod.LIGHT_TABLE_BUDGET_MB = 0.0 if variant == "per-step light_state" else 64.0


def set_scene(variant: str) -> None:
    build_mod._KERNEL = None if variant == "torch ops" else FRAME_KERNEL


def set_bookkeeping(variant: str) -> None:
    sim_mod._SCENE_KERNEL = None if variant == "torch ops" else FRAME_KERNEL


def set_arrive(variant: str) -> None:
    sim_mod.Simulator._arrive_kernel = (
        (lambda self: None) if variant == "torch ops" else ARRIVE_KERNEL)


ARRIVE_KERNEL = sim_mod.Simulator._arrive_kernel


def set_progress(variant: str) -> None:
    gathers._KERNEL = None if variant == "torch ops" else FRAME_KERNEL


FRAME_KERNEL = build_mod._KERNEL


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["lights", "scene", "progress", "gathers", "bookkeeping",
                                     "arrive"])
    ap.add_argument("cache")
    ap.add_argument("ckpt")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(1)
    acc, build = [0.0], [0.0]
    if a.what == "lights":
        variants, switch, part = ["per-step light_state", "run's light table"], set_lights, \
            "_light_of"
        timed(sim_mod.Simulator, "_light_of", acc)
        timed(sim_mod.Simulator, "_light_table", build)
    elif a.what == "scene":
        variants, switch, part = ["torch ops", "kernel"], set_scene, "scene"
        timed(policies.Observation, "scene", acc)
    elif a.what == "progress":
        variants, switch, part = ["torch ops", "kernel"], set_progress, "_update_progress"
        timed(sim_mod.Simulator, "_update_progress", acc)
    elif a.what in ("bookkeeping", "arrive"):
        variants, part = ["torch ops", "kernel"], "bookkeeping stage"
        switch = set_bookkeeping if a.what == "bookkeeping" else set_arrive
    else:  # the gathers switch also switches advance: time only the gathers
        variants, switch, part = ["torch ops", "kernel"], set_progress, "waypoints+corridor"
        timed(sim_mod.Simulator, "waypoints", acc)
        timed(sim_mod.Simulator, "corridor", acc)
    cache = Cache(a.cache)
    net = RoadNetwork.load(cache.network_path)
    cfg = replace(ev.EvalConfig(), long_s=800.0)
    learned = ev.learned_method(a.ckpt, net)
    jobs = [(period, start, n, 0) for _, period, start, n in ev._long_periods(cache, cfg)]
    res = {v: {"part_us": [], "build_ms": [], "cpu_ms": []} for v in variants}
    pos = {}
    learned.episodes(jobs)  # warm-up
    for _ in range(a.reps):
        for v in variants:
            switch(v)
            acc[0] = build[0] = 0.0
            c0 = time.thread_time()
            ros = learned.episodes(jobs)
            steps = ros[0].n_steps - 1
            res[v]["cpu_ms"].append(1e3 * (time.thread_time() - c0) / steps)
            if a.what in ("bookkeeping", "arrive"):
                acc[0] = sum(r.timings["bookkeeping"] for r in ros)
            res[v]["part_us"].append(1e6 * acc[0] / steps)
            res[v]["build_ms"].append(1e3 * build[0])
            pos.setdefault(v, [r.pos for r in ros])
    for v, r in res.items():
        extra = ("; table built in " + " ".join(f"{x:.1f}" for x in r["build_ms"]) + " ms/run"
                 if a.what == "lights" else "")
        print(f"{v:>21}: {part} " + " ".join(f"{x:.0f}" for x in r["part_us"]) + " us/step"
              + extra + "; rollouts " + " ".join(f"{x:.2f}" for x in r["cpu_ms"])
              + " ms/step (thread CPU)")
    ratio = np.median(res[variants[1]]["cpu_ms"]) / np.median(res[variants[0]]["cpu_ms"])
    print(f"median rollout ratio {ratio:.3f}; frame kernel built: {build_mod._KERNEL is not None}")
    same = all(np.array_equal(x, y, equal_nan=True) for x, y in zip(*pos.values()))
    print("positions bit-identical:", same)


if __name__ == "__main__":
    main()
