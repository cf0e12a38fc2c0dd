"""Eleventh stop A/B: ``benchmarks/bench_prepare.py`` of two checkouts on the same raw data,
alternated, each run in a fresh process whose ``lasil_pyg`` is the checkout's own (checked:
it prints any package module loaded from elsewhere).

Usage: ``python ab_prepare.py DATA ROUNDS NAME=TREE NAME=TREE``, e.g. with the eighth stop's
commit in a worktree (``git worktree add WT 3840974 && (cd WT && python setup.py build_ext
--inplace)``): ``python ab_prepare.py BENCH/bench_raw 3 3840974=WT HEAD=.``.
"""

from __future__ import annotations

import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

CODE = r'''
import runpy, sys
tree, data, out = sys.argv[1:4]
sys.argv = ["bench_prepare.py", data, "--workers", "1", "--lights-from-net", "--out", out]
try:
    runpy.run_path(tree + "/benchmarks/bench_prepare.py", run_name="__main__")
except SystemExit:
    pass
foreign = sorted({m.__file__ for n, m in list(sys.modules.items()) if n.startswith("lasil_pyg")
                  and getattr(m, "__file__", None) and not m.__file__.startswith(tree)})
print("FOREIGN MODULES:", foreign)
'''


def main(data: str, rounds: int, trees: dict[str, str]) -> None:
    res: dict[str, list[float]] = {k: [] for k in trees}
    for r in range(rounds):
        for name, tree in trees.items():
            out = subprocess.run([sys.executable, "-c", CODE, tree, data, f"/tmp/abprep_{name}"],
                                 env={**os.environ, "PYTHONPATH": tree}, capture_output=True,
                                 text=True, cwd=tree).stdout
            m = re.search(r"worker CPU ([\d.]+) s = ([\d.]+) ms per track", out)
            foreign = [line for line in out.splitlines() if line.startswith("FOREIGN")]
            print(name, r, m.group(0) if m else out[-500:], foreign, flush=True)
            res[name].append(float(m.group(2)))
    for k, v in res.items():
        print(k, "median ms/track", statistics.median(v), v)


if __name__ == "__main__":
    pairs = dict(a.split("=", 1) for a in sys.argv[3:])
    main(sys.argv[1], int(sys.argv[2]), {k: str(Path(v).resolve()) for k, v in pairs.items()})
