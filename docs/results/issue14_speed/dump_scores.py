"""Dump the evaluate scores of a LASIL checkpoint and the SUMO baseline (short and long term,
one seed) as JSON, to compare two trees' metrics byte for byte.

Usage: ``python dump_scores.py CACHE CKPT CALIBRATION_DIR OUT.json`` (with ``tree_python.py
TREE dump_scores.py ...`` for another checkout's package). Eighth stop: the outputs at fb7fc04
and at 43429f3 (the leader search and the length-2 reductions rewritten) were identical.
"""

import json
import sys
from pathlib import Path

import torch

from lasil_pyg import evaluate as ev
from lasil_pyg.baselines.calibration import calibrate_cache
from lasil_pyg.data.cache import Cache
from lasil_pyg.roads.network import RoadNetwork

cache_dir, ckpt, cal_dir, out = sys.argv[1:5]
torch.set_num_threads(1)
cache = Cache(cache_dir)
net = RoadNetwork.load(cache.network_path)
methods = {"lasil": ev.learned_method(ckpt, net),
           "sumo": ev.sumo_method(net, cache.network_path, calibrate_cache(cache, Path(cal_dir)))}
cfg = ev.EvalConfig(n_scenes=2, n_rollouts=4, long_s=800.0)
res, _ = ev.evaluate_methods(cache, methods, net, "all", [0], cfg, log=None)
Path(out).write_text(json.dumps(res, sort_keys=True, default=float))
