"""``lasil-pyg synth``: generate a synthetic pNEUMA-format dataset with SUMO.

Presets: ``town`` (netgenerate 7x5 downtown grid, 15 signalised junctions, mixed 1-2 lane
streets, two one-way streets, ~150-250 vehicles at once, 4 days x 2 periods x 5 min; frames
every 0.4 s by default so the dataset stays tens of MB), ``tiny`` (4x3 grid, 2 lights, tens
of vehicles, 2 days x 2 periods x 1 min at 0.2 s frames: seconds, for tests), ``downtown``
(a real network and its recorded demand, ``--net`` + ``--routes``, e.g. the Athens period
nets: at most 17,500 recorded vehicles/h, about half, and drivers aiming at 60 % of their
usual desired speed, so that SUMO's kinematics match the real pNEUMA sample's; 2 days x 2 x
5 min at 0.4 s frames),
and any SUMO net with ``--net`` (pNEUMA's 0.04 s frames by default). Without ``--routes``
the demand is random origin/destination trips with pNEUMA's type mix.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from lasil_pyg import validation as V
from lasil_pyg.synth.presets import PRESETS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="defaults to use (default: town, or 'net' when --net is given)")
    parser.add_argument("--net", type=Path, default=None,
                        help="any SUMO net (.net.xml[.gz]) instead of the preset's grid")
    parser.add_argument("--routes", type=Path, default=None,
                        help="SUMO route file with types car/taxi/motorcycle/bus/"
                             "MediumVehicle/HeavyVehicle (default: generated trips)")
    parser.add_argument("--out", type=Path, default=Path("data_out/synth"),
                        help="output folder (raw/, ground_truth/, network.net.xml, manifest)")
    parser.add_argument("--days", type=V.positive_int, default=None,
                        help="recording days (town: 4)")
    parser.add_argument("--periods-per-day", type=V.positive_int, default=None,
                        help="consecutive recording periods per day (town: 2)")
    parser.add_argument("--period-minutes", type=V.positive_float, default=None,
                        help="length of a period, whole minutes (town: 5)")
    parser.add_argument("--frame-dt", type=V.float_in(0.0, 60.0, lo_open=True), default=None,
                        help="frame spacing of the written files in s (pNEUMA: 0.04; "
                             "town: 0.4 to stay tens of MB, tiny: 0.2, --net: 0.04)")
    parser.add_argument("--seed", type=V.seed, default=0, help="seed of everything (default 0)")
    parser.add_argument("--test-days", type=V.non_negative_int, default=1,
                        help="last days marked 'test' in the manifest (default 1)")
    parser.add_argument("--warmup", type=V.non_negative_float, default=None, dest="warmup_s",
                        help="SUMO seconds simulated before the first period of a day")
    parser.add_argument("--step-length", type=V.float_in(0.0, 10.0, lo_open=True), default=None,
                        help="SUMO step length in s (default 0.2)")
    parser.add_argument("--veh-per-hour", type=V.positive_float, default=None,
                        help="generated demand (trips per hour)")
    parser.add_argument("--lateral-resolution", type=V.positive_float, default=None,
                        help="SUMO sublane width in m (default 0.8)")
    parser.add_argument("--noise", type=V.non_negative_float, default=None, dest="noise_sigma_m",
                        help="std of the AR(1) position noise in m (default 0.15)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an earlier run's outputs in a non-empty --out (raw/, "
                             "ground_truth/, sumo/, network.net.xml, manifest.json; other "
                             "files are kept); without it a non-empty --out is refused")
    parser.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    from lasil_pyg.synth.generator import generate

    preset = args.preset or ("net" if args.net is not None else "town")
    if preset == "net" and args.net is None:
        raise SystemExit("lasil-pyg synth: --preset net needs --net FILE")
    try:
        generate(preset, args.out, args.seed, net=args.net, routes=args.routes,
                 days=args.days, periods_per_day=args.periods_per_day,
                 period_minutes=args.period_minutes, frame_dt=args.frame_dt,
                 test_days=args.test_days, warmup_s=args.warmup_s,
                 step_length=args.step_length, veh_per_hour=args.veh_per_hour,
                 lateral_resolution=args.lateral_resolution,
                 noise_sigma_m=args.noise_sigma_m, quiet=args.quiet, overwrite=args.overwrite)
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        # user errors (bad arguments, existing output, missing input): one line, no traceback
        print(f"lasil-pyg synth: error: {err}", file=sys.stderr)
        return 2
    return 0

