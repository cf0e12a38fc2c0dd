"""A non-default feature layout (n_past 8, n_waypoints 20, max_neighbors 4) through
``fit -> simulate -> evaluate`` on a tiny cache (a SUMO grid net, recorded-like traffic)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
LAYOUT_ARGS = ["--data.n_past", "8", "--data.n_waypoints", "20", "--data.max_neighbors", "4"]


def _grid_cache(root: Path) -> Path:
    """Three periods on a 3x3 grid: training days d0 (train) and d1 (validation), test d2."""
    from test_baselines import _grid_net, _period_on_net

    from lasil_pyg.data.cache import CacheManifest, PeriodInfo
    from lasil_pyg.roads.network import RoadNetwork

    net_path = _grid_net(root.parent)
    net = RoadNetwork.load(net_path, use_cache=False)
    infos = []
    for k, (day, split) in enumerate((("d0", "train"), ("d1", "train"), ("d2", "test"))):
        p = _period_on_net(net, n_vehicles=12, n_total_steps=120, seed=k)
        p.period_id = f"p{k}"
        p.save(root / "periods" / p.period_id)
        infos.append(PeriodInfo(p.period_id, day, split, f"p{k}.csv", p.n_vehicles,
                                p.n_total_steps))
    shutil.copy(net_path, root / "network.net.xml")
    CacheManifest(periods=infos, network="network.net.xml",
                  extra={"synthetic": True}).save(root / "manifest.json")
    return root


def _config(path: Path) -> Path:
    """demo_lasil.yaml with a few steps, a learner rollout and a validation rollout in them."""
    cfg = yaml.safe_load((CONFIGS / "demo_lasil.yaml").read_text())
    cfg["trainer"].update(max_steps=4, val_check_interval=2, limit_val_batches=1,
                          log_every_n_steps=1, enable_progress_bar=False)
    for cb in cfg["trainer"]["callbacks"]:
        args = cb.setdefault("init_args", {})
        name = cb["class_path"].rsplit(".", 1)[-1]
        if name == "LearnerRolloutCallback":
            args.update(every_n_steps=2, rollout_steps=6)
        elif name in ("ClosedLoopValidationCallback", "RolloutAnimationCallback"):
            args.update(rollout_steps=5)
        elif name in ("TrajectoryFigureCallback",):
            args.update(every_n_validations=1)
    cfg["model"]["init_args"].update(hidden=32, buffer_capacity=50)
    cfg["data"].update(batch_size=2, val_stride=20, val_max_scenes=2)
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.slow
def test_non_default_layout_fit_simulate_evaluate(tmp_path, capsys):
    from lasil_pyg.cli import main as cli_main
    from lasil_pyg.train_cli import main as fit_main

    cache = _grid_cache(tmp_path / "cache")
    cfg = _config(tmp_path / "layout8.yaml")
    # an inconsistent layout is refused when the configuration is read, naming the setting
    for bad, name in ((["--data.n_waypoints", "1"], "n_waypoints"),
                      (["--data.n_past", "8", "--data.n_waypoints", "400"], "n_waypoints")):
        rc = fit_main(["fit", "--config", str(cfg), "--data.cache_dir", str(cache),
                       "--run_root", str(tmp_path / "bad"), "--trainer.logger", "false", *bad])
        assert rc == 2 and name in capsys.readouterr().err
    rc = fit_main(["fit", "--config", str(cfg), "--data.cache_dir", str(cache),
                   "--run_root", str(tmp_path / "runs"), "--trainer.logger", "false",
                   *LAYOUT_ARGS])
    assert rc in (0, None), capsys.readouterr().err
    ckpt = tmp_path / "runs" / "layout8" / "checkpoints" / "last.ckpt"
    meta = torch.load(ckpt, weights_only=True, map_location="cpu")["lasil_pyg"]
    assert {k: meta["feature_layout"][k] for k in ("n_past", "n_waypoints")} == \
        {"n_past": 8, "n_waypoints": 20}

    from lasil_pyg.checkpoints import load_lasil_module

    module = load_lasil_module(ckpt, map_location="cpu")
    assert (module.scene_cfg.n_past, module.scene_cfg.n_waypoints,
            module.scene_cfg.max_neighbors) == (8, 20, 4)
    assert module.layout.ctx_dim == 6 + 3 * 20 + 6 + 2

    # simulate the test period with the checkpoint's policy
    out = tmp_path / "sim"
    assert cli_main(["simulate", "--cache", str(cache), "--period", "p2", "--duration", "6",
                     "--out", str(out), "--ckpt", str(ckpt), "--no-progress"]) in (0, None)
    npz = next(out.rglob("*.npz"))
    with np.load(npz) as f:
        pos, active = f["pos"], f["active"]
    assert active.any() and np.isfinite(pos[active]).all()

    # evaluate: both protocols, finite scores
    res_dir = tmp_path / "eval"
    assert cli_main(["evaluate", "--lasil", str(ckpt), "--cache", str(cache), "--scenes", "2",
                     "--rollouts", "2", "--long-seconds", "8", "--out", str(res_dir)]) in (0, None)
    res = json.loads((res_dir / "results.json").read_text())["results"]
    row = next(v for k, v in res.items() if "LASIL" in k)
    assert np.isfinite(row["short"]["pos_rmse"]["mean"])
    assert np.isfinite(row["long"]["density_rmse"]["mean"])
    # --resume takes the stored (method, seed) result back: no rollout, the same table
    capsys.readouterr()
    assert cli_main(["evaluate", "--lasil", str(ckpt), "--cache", str(cache), "--scenes", "2",
                     "--rollouts", "2", "--long-seconds", "8", "--out", str(res_dir),
                     "--resume"]) in (0, None)
    assert "seed 0: resumed from" in capsys.readouterr().out
    assert json.loads((res_dir / "results.json").read_text())["results"] == res

    # what-if on an unchanged copy of the network, two seeds as replicas: seed k is compared
    # with seed k (common random numbers), so the change is ~0 for every seed
    same = tmp_path / "same.net.xml"
    shutil.copy(cache / "network.net.xml", same)
    wi = tmp_path / "whatif"
    assert cli_main(["whatif", "--ckpt", str(ckpt), "--cache", str(cache), "--net", str(same),
                     "--seconds", "8", "--seeds", "2", "--out", str(wi)]) in (0, None)
    rep = json.loads((wi / "whatif.json").read_text())
    assert rep["seeds"] == [0, 1] and len(rep["mean_abs_density_change_per_seed"]) == 2
    assert max(rep["mean_abs_density_change_per_seed"]) < 1e-3
    assert set(rep["largest_density_changes_std"]) == set(rep["largest_density_changes"])
    assert (wi / "whatif_change.png").is_file()
