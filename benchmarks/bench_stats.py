"""Realism table: the real pNEUMA sample next to ``lasil-pyg synth`` output.

    python benchmarks/bench_stats.py                      # synth --preset town (seed 0) first
    python benchmarks/bench_stats.py --synth data_out/synth [--synth other_dir ...]
    python benchmarks/bench_stats.py --preset town --seed 1 --json stats.json

The real sample (``../shared/data/pneuma_sample/sample_long.csv``, six real vehicles in the
long format ``id,frame,lon,lat,v,a_x,a_y``) is read directly by ``lasil_pyg.stats`` (no
conversion to the raw format is needed). Every column is measured the same way: speeds,
accelerations and jerks from positions on a 0.4 s grid (see ``lasil-pyg stats --help``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from lasil_pyg import stats as S

SAMPLE = (Path(__file__).resolve().parents[2] / "shared" / "data" / "pneuma_sample"
          / "sample_long.csv")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--synth", type=Path, action="append", default=None,
                    help="existing synth output folders (default: generate --preset)")
    ap.add_argument("--preset", default="town")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample", type=Path, default=SAMPLE)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as td:
        folders = args.synth
        if not folders:
            from lasil_pyg.synth import generate

            t = time.perf_counter()
            folders = [generate(args.preset, Path(td) / args.preset, seed=args.seed,
                                quiet=True)]
            print(f"synth --preset {args.preset} --seed {args.seed}: "
                  f"{time.perf_counter() - t:.1f} s")
        for f in folders:
            label = f"synth {f.name}" if f.name != "raw" else f"synth {f.parent.name}"
            results[label] = S.realism(S.load_kinematics(f))
    if args.sample.is_file():
        results["real sample"] = S.realism(S.load_kinematics(args.sample))
    else:
        print(f"real sample {args.sample} not found: synthetic columns only")
    print(S.format_table(results))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
