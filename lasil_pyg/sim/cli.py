"""``lasil-pyg simulate``: closed-loop rollout of a policy on one prepared period.

Example::

    lasil-pyg simulate --ckpt last.ckpt --cache CACHE --period P --start 60 --duration 800 \\
        --out runs/sim --export pneuma,fcd,npz

``--start`` and ``--duration`` are in seconds of period time (steps of 0.4 s). Writes to
``--out``: ``rollout.npz`` (arrays of the :class:`~lasil_pyg.sim.simulator.Rollout`),
``summary.json`` (removals by reason, counters, per-stage timings, memory samples) and the
requested exports (``simulated.csv`` in raw pNEUMA format, ``simulated.fcd.xml``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lasil_pyg import validation as V

EXPORTS = ("npz", "pneuma", "fcd")
OUTPUT_FILES = ("rollout.npz", "summary.json", "simulated.csv", "simulated.fcd.xml")
"""Everything a run writes to ``--out``: the only files ``--overwrite`` removes."""
MAX_ROLLOUT_BYTES = 8 * 2**30
"""A ``--duration`` whose rollout arrays would exceed this is refused before simulating."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cache", required=True, help="prepared cache directory")
    parser.add_argument("--period", required=True, help="period id in the cache")
    parser.add_argument("--start", type=V.non_negative_float, default=0.0,
                        help="start time in s of period time (default 0)")
    parser.add_argument("--duration", type=V.sim_seconds, default=800.0,
                        help="simulated time in s (default 800)")
    parser.add_argument("--out", required=True,
                        help="output directory (must be empty or new, unless --overwrite)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's outputs in --out (all of them, so no "
                             "stale export is left beside the new results)")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--ckpt", help="LASILModule checkpoint (the learned policy)")
    src.add_argument("--policy", choices=("replay", "cv"),
                     help="non-learned controller: log replay or constant velocity")
    parser.add_argument("--mean", action="store_true",
                        help="take the policy's mean instead of sampling")
    parser.add_argument("--no-project", action="store_true",
                        help="do not project plans onto the road")
    parser.add_argument("--no-lqr", action="store_true", help="do not smooth plans with LQR")
    parser.add_argument("--lqr-discretisation", choices=("paper", "exact"), default="paper")
    parser.add_argument("--goal-threshold", type=V.positive_float, default=10.0,
                        help="exit distance to the final recorded position (m)")
    parser.add_argument("--device", type=V.device, default="cpu")
    parser.add_argument("--seed", type=V.seed, default=0)
    parser.add_argument("--export", default="npz",
                        help=f"comma-separated subset of {','.join(EXPORTS)} (default npz)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--threads", type=V.non_negative_int, default=1,
                        help="torch intra-op threads (0: torch's default); 1 is fastest for "
                             "per-step graphs on small CPUs, as in `evaluate` and `demo`")


def _exports(text: str) -> list[str]:
    out = [e.strip() for e in text.split(",") if e.strip()]
    bad = [e for e in out if e not in EXPORTS]
    if bad:
        raise SystemExit(f"lasil-pyg simulate: --export: unknown format(s) {bad}; "
                         f"choose from {list(EXPORTS)}")
    return out


def check_output_dir(out: Path, overwrite: bool) -> None:
    """Refuse a non-empty ``out`` unless ``overwrite`` (then remove the earlier outputs).

    Checked before simulating, so a refusal costs nothing; without it, files of an earlier
    run (e.g. its ``simulated.csv`` when this run exports only npz) would sit beside the new
    results as if they belonged to them.
    """
    if out.exists() and not out.is_dir():
        raise SystemExit(f"lasil-pyg simulate: --out {out}: exists and is not a folder")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if not entries:
        return
    if not overwrite:
        shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        raise SystemExit(f"lasil-pyg simulate: --out {out}: folder is not empty ({shown}); "
                         "choose a new folder or pass --overwrite to replace the earlier "
                         "results")
    for name in OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)


def build_policy(args, period):
    """(policy, scene_cfg) from ``--ckpt`` or ``--policy`` (replay when neither is given)."""
    from lasil_pyg.sim.policies import ConstantVelocityPolicy, LearnedPolicy, LogReplayPolicy

    if args.ckpt:
        from lasil_pyg.checkpoints import CheckpointError, load_lasil_module

        ckpt = Path(args.ckpt)
        if not ckpt.is_file():
            raise SystemExit(f"lasil-pyg simulate: --ckpt {ckpt}: no such file")
        try:  # weights_only=True: a crafted file is refused, never executed
            module = load_lasil_module(ckpt, map_location=args.device)
        except CheckpointError as err:
            raise SystemExit(f"lasil-pyg simulate: --ckpt: {err}") from None
        return (LearnedPolicy(module.policy, module.scene_cfg, sample=not args.mean,
                              device=args.device), module.scene_cfg)
    if args.policy == "cv":
        return ConstantVelocityPolicy(), None
    return LogReplayPolicy(period), None


def run(args) -> int:
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.roads.network import RoadNetwork
    from lasil_pyg.sim.simulator import SimConfig, Simulator

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    exports = _exports(args.export)
    out = Path(args.out)
    check_output_dir(out, args.overwrite)
    cache = Cache(args.cache)
    period = cache.period(args.period)
    network = RoadNetwork.load(cache.network_path)
    start = int(round(args.start / period.dt))
    n_steps = int(round(args.duration / period.dt))
    if not 0 <= start < period.n_total_steps:
        raise SystemExit(f"lasil-pyg simulate: --start {args.start} s is outside period "
                         f"{args.period!r} (0 .. {period.n_total_steps * period.dt:.1f} s)")
    need = (n_steps + 1) * max(period.n_vehicles, 1) * 9  # rollout: 2 x f32 + flag per slot
    if need > MAX_ROLLOUT_BYTES:
        raise ValueError(f"--duration {args.duration:g} s: the rollout of period "
                         f"{args.period!r} ({period.n_vehicles} vehicles x {n_steps} steps) "
                         f"would need {need / 2**30:.0f} GiB; give a shorter --duration")
    policy, scene_cfg = build_policy(args, period)
    cfg = SimConfig(project=not args.no_project, lqr=not args.no_lqr, sample=not args.mean,
                    goal_threshold=args.goal_threshold,
                    lqr_discretisation=args.lqr_discretisation, seed=args.seed,
                    device=args.device)
    sim = Simulator(period, network, policy, cfg, scene_cfg)
    t0 = time.perf_counter()
    rollout = sim.run(start, n_steps, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    summary = rollout.summary()
    summary.update({
        "period": args.period, "cache": str(args.cache), "policy": args.ckpt or args.policy
        or "replay", "config": vars(cfg), "wall_s": wall,
        "agent_steps_per_s": rollout.counters["agent_steps"] / wall if wall > 0 else None,
    })
    if "npz" in exports:
        rollout.save_npz(out / "rollout.npz")
    if "pneuma" in exports:
        from lasil_pyg.sim.export import rollout_to_pneuma_csv

        if network.geo is None:
            raise SystemExit(f"lasil-pyg simulate: {cache.network_path} has no geo-reference; "
                             "cannot export pNEUMA lon/lat")
        rollout_to_pneuma_csv(rollout, period, network.geo, out / "simulated.csv")
    if "fcd" in exports:
        from lasil_pyg.sim.export import rollout_to_fcd_xml

        rollout_to_fcd_xml(rollout, period, out / "simulated.fcd.xml", network=network)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    rem = summary["removals"]
    print(f"simulated {n_steps} steps ({args.duration:.0f} s) of period {args.period}: "
          f"{summary['vehicles']} vehicles, removals {rem}, counters {summary['counters']}, "
          f"{summary['agent_steps_per_s']:.0f} agent-steps/s -> {out}")
    return 0
