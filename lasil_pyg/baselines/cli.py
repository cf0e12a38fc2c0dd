"""``lasil-pyg baseline sumo --cache CACHE``: calibrate IDM, run SUMO, evaluate.

Calibration uses the cache's training periods (:func:`lasil_pyg.baselines.idm.calibrate`);
the fitted values, the fit errors and the parameters that ended on a bound are printed and
written to ``OUT/idm_calibration.{md,json}``. The baseline is then scored by the same
protocols as a checkpoint (:mod:`lasil_pyg.evaluate`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lasil_pyg import validation as V
from lasil_pyg.baselines.calibration import calibrate_cache  # also re-exported from here


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("which", choices=("sumo",), help="baseline (only 'sumo')")
    parser.add_argument("--cache", required=True, help="prepared cache directory")
    parser.add_argument("--protocol", choices=("short", "long", "all"), default="all")
    parser.add_argument("--seeds", type=V.positive_int, default=1)
    parser.add_argument("--scenes", type=V.positive_int, default=32)
    parser.add_argument("--rollouts", type=V.positive_int, default=20)
    parser.add_argument("--long-seconds", type=V.sim_seconds, default=800.0)
    parser.add_argument("--area", default=None, help="evaluation-area file (edge ids)")
    parser.add_argument("--lights", choices=("schedule", "network"), default="schedule",
                        help="light programs: the period's schedule (default) or the net's")
    parser.add_argument("--calibration-steps", type=V.positive_int, default=None,
                        help="use only the first N steps of each training period")
    parser.add_argument("--out", default="results/sumo")
    from lasil_pyg.evaluate import add_resume_argument

    add_resume_argument(parser)


def run(args: argparse.Namespace) -> int:
    from lasil_pyg.baselines.sumo import SumoConfig
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.evaluate import (
        EvalConfig,
        evaluate_resumable,
        is_synthetic,
        load_area,
        sumo_method,
        write_results,
    )
    from lasil_pyg.roads.network import RoadNetwork

    cache = Cache(args.cache)
    net = RoadNetwork.load(cache.network_path)
    out = Path(args.out)
    cal = calibrate_cache(cache, out, max_steps=args.calibration_steps)
    cfg = EvalConfig(n_scenes=args.scenes, n_rollouts=args.rollouts,
                     long_s=args.long_seconds, area=load_area(net, args.area))
    methods = {"SUMO": sumo_method(net, cache.network_path, cal,
                                         SumoConfig(lights=args.lights))}
    results, _ = evaluate_resumable(cache, methods, net, args.protocol,
                                    list(range(args.seeds)), cfg, out, args.resume,
                                    command="baseline sumo")
    print(write_results(results, out, f"SUMO baseline on {cache.root.name}",
                        is_synthetic(cache), cfg))
    return 0
