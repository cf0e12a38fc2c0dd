"""`lasil-pyg fit|validate|test` (LightningCLI): configs, overrides, runs, resume after a kill."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from lasil_pyg.datamodules.pneuma import make_toy_cache
from lasil_pyg.train_cli import main

CONFIGS = sorted((Path(__file__).parents[1] / "configs").glob("*.yaml"))
OVERLAYS = {"no_lqr.yaml": ("lasil.yaml", "lqr"), "no_projection.yaml": ("lasil.yaml", "project")}
"""Ablation overlays: name -> (the base config they are stacked on, the model key they switch)."""
BASES = {**{k: v[0] for k, v in OVERLAYS.items()}, "demo_rl.yaml": "marl.yaml"}
"""Every overlay config -> the base it is stacked on."""


def config_args(name: str) -> list[str]:
    """``--config`` arguments of a config, an overlay stacked on its base."""
    folder = CONFIGS[0].parent
    base = [str(folder / BASES[name])] if name in BASES else []
    return [a for path in [*base, str(folder / name)] for a in ("--config", path)]
SMALL = ["--data.crop_radius", "30", "--data.max_agents", "8", "--data.batch_size", "2",
         "--model.hidden", "32", "--trainer.enable_progress_bar", "false",
         "--trainer.limit_val_batches", "1"]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return make_toy_cache(tmp_path_factory.mktemp("cache"), n_train=2, n_test=1, n_vehicles=16,
                          n_total_steps=90)


def test_all_configs_present():
    names = {p.name for p in CONFIGS}
    assert {"lasil.yaml", "bc.yaml", "no_context.yaml", "no_projection.yaml", "no_lqr.yaml",
            "demo_lasil.yaml", "demo_bc.yaml"} <= names


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda p: p.stem)
def test_print_config(cfg, capsys):
    assert main(["fit", *config_args(cfg.name), "--model.lr", "0.001", "--print_config"]) == 0
    out = capsys.readouterr().out
    assert "variant:" in out and "lr: 0.001" in out and "cache_dir:" in out


def test_ablation_switches_in_configs(capsys):
    def printed(name):
        main(["fit", *config_args(name), "--print_config"])
        return capsys.readouterr().out

    assert "project: false" in printed("no_projection.yaml")
    assert "lqr: false" in printed("no_lqr.yaml")
    assert "variant: naive_vae" in printed("no_context.yaml")
    assert "variant: bc" in printed("bc.yaml")
    assert "hidden: 512" in printed("lasil.yaml")


@pytest.mark.parametrize("overlay", sorted(OVERLAYS))
def test_ablation_overlay_changes_one_key_of_its_base(overlay, capsys):
    # `--config lasil.yaml --config no_lqr.yaml` resolves to lasil.yaml with model.lqr false
    base_name, key = OVERLAYS[overlay]
    folder = CONFIGS[0].parent

    def resolved(*args):
        assert main(["fit", *args, "--print_config"]) == 0
        return yaml.safe_load(capsys.readouterr().out)

    assert yaml.safe_load((folder / overlay).read_text()) == {"model": {key: False}}
    base = resolved("--config", str(folder / base_name))
    stacked = resolved(*config_args(overlay))
    init = base["model"]["init_args"]  # model: {class_path, init_args} (subclass mode)
    assert init[key] is True and stacked["model"]["init_args"][key] is False
    assert stacked == {**base, "model": {**base["model"], "init_args": {**init, key: False}}}
    assert stacked == resolved("--config", str(folder / base_name), f"--model.{key}", "false")


def test_stacked_configs_run_in_the_folder_of_the_last(tmp_path):
    from lasil_pyg.train_cli import LASILCLI

    cli = LASILCLI.__new__(LASILCLI)
    cli.subcommand = None
    cli.config = {"config": [Path("configs/lasil.yaml"), Path("configs/no_lqr.yaml")],
                  "run_root": str(tmp_path)}
    assert cli._run_dir() == (tmp_path / "no_lqr", "no_lqr")


def test_bad_arguments_and_inputs(cache_dir, tmp_path, capsys):
    cfg = str(CONFIGS[0].parent / "demo_bc.yaml")
    assert main(["fit", "--config", cfg, "--trainer.logger", "NopeLogger"]) != 0
    assert main(["fit", "--config", cfg, "--model.variant", "gail"]) != 0
    bad = tmp_path / "bad"
    shutil.copytree(cache_dir, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["feature_layout"]["n_waypoints"] = 20
    (bad / "manifest.json").write_text(json.dumps(m))
    rc = main(["fit", "--config", cfg, "--data.cache_dir", str(bad), "--trainer.logger", "false",
               "--run_root", str(tmp_path / "runs"), *SMALL])
    assert rc == 2
    assert "n_waypoints" in capsys.readouterr().err
    rc = main(["fit", "--config", cfg, "--data.cache_dir", str(tmp_path / "missing"),
               "--trainer.logger", "false", "--run_root", str(tmp_path / "runs")])
    assert rc == 2


def _base(tmp_path, name="demo_bc.yaml") -> list[str]:
    return ["--config", str(CONFIGS[0].parent / name), "--data.cache_dir", str(tmp_path / "c"),
            "--run_root", str(tmp_path / "runs")]


def test_scene_settings_are_linked_from_data_to_the_model(tmp_path):
    from lasil_pyg.models.lasil_module import LASILModule
    from lasil_pyg.train_cli import build_cli

    cli = build_cli([*_base(tmp_path), "--data.n_past", "8", "--data.edge_heading", "true",
                     "--data.radius", "12.5", "--trainer.logger", "false"], run=False)
    assert isinstance(cli.model, LASILModule) and cli.model.variant == "bc"
    scene = cli.model.scene_cfg
    assert (scene.n_past, scene.edge_heading, scene.radius) == (8, True, 12.5)
    assert scene.origin_noise_std == 2.0  # the model's own setting
    assert cli.datamodule.scene_cfg == cli.model.expert_scene_cfg
    assert cli.model.layout.n_past == 8 and cli.model.hparams.n_past == 8


def test_rl_module_runs_under_the_same_cli_with_the_scene_link(tmp_path):
    from lasil_pyg.models.rl_module import RLModule
    from lasil_pyg.train_cli import build_cli

    folder = CONFIGS[0].parent
    cli = build_cli(["--config", str(folder / "marl.yaml"), "--config",
                     str(folder / "demo_rl.yaml"), "--data.cache_dir", str(tmp_path / "c"),
                     "--run_root", str(tmp_path / "runs"), "--data.n_waypoints", "20",
                     "--trainer.logger", "false"], run=False)
    assert isinstance(cli.model, RLModule) and cli.model.variant == "marl"
    assert cli.model.scene_cfg.n_waypoints == 20 == cli.datamodule.scene_cfg.n_waypoints


def test_scene_keys_under_model_are_an_error_naming_the_data_key(tmp_path, capsys):
    assert main(["fit", *_base(tmp_path), "--model.n_past", "8"]) == 2
    err = capsys.readouterr().err
    assert "--model.n_past" in err and "data.n_past" in err
    old = tmp_path / "old.yaml"
    old.write_text("model:\n  init_args:\n    radius: 10.0\n")
    assert main(["fit", *_base(tmp_path), "--config", str(old)]) == 2
    err = capsys.readouterr().err
    assert "model.radius" in err and "data.radius" in err and str(old) in err


def test_model_class_without_the_scene_arguments_is_refused(tmp_path, capsys):
    cfg = tmp_path / "boring.yaml"
    cfg.write_text("model:\n  class_path: lightning.pytorch.demos.boring_classes.BoringModel\n")
    rc = main(["fit", "--config", str(cfg), "--data.cache_dir", str(tmp_path / "c"),
               "--run_root", str(tmp_path / "runs"), "--trainer.logger", "false"])
    assert rc == 2 and "does not accept the scene arguments" in capsys.readouterr().err


def test_trainer_logger_defaults_to_offline_wandb_in_the_run_folder(tmp_path, capsys):
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger, WandbLogger

    from lasil_pyg.train_cli import build_cli

    assert main(["fit", *_base(tmp_path), "--print_config"]) == 0
    logger = yaml.safe_load(capsys.readouterr().out)["trainer"]["logger"]
    assert logger["class_path"] == "lightning.pytorch.loggers.WandbLogger"
    assert logger["init_args"]["project"] == "lasil-pyg"
    assert logger["init_args"]["log_model"] is False
    run = tmp_path / "runs" / "demo_bc"
    cli = build_cli(_base(tmp_path), run=False)
    assert isinstance(cli.trainer.logger, WandbLogger)
    assert cli.trainer.logger.save_dir == str(run)
    assert cli.trainer.logger._wandb_init["name"] == "demo_bc"  # the wandb run's name
    assert cli.trainer.default_root_dir == str(run)
    ckpts = [cb for cb in cli.trainer.callbacks if type(cb).__name__ == "ModelCheckpoint"]
    assert ckpts and all(Path(cb.dirpath) == (run / "checkpoints").resolve() for cb in ckpts)
    cli = build_cli([*_base(tmp_path), "--trainer.logger", "CSVLogger"], run=False)
    assert isinstance(cli.trainer.logger, CSVLogger)
    assert Path(cli.trainer.logger.log_dir).parent == run / "csv"
    cli = build_cli([*_base(tmp_path), "--trainer.logger", "TensorBoardLogger",
                     "--trainer.logger.name", "tb", "--run_name", "x"], run=False)
    assert isinstance(cli.trainer.logger, TensorBoardLogger)
    assert Path(cli.trainer.logger.log_dir).parent == tmp_path / "runs" / "x" / "tb"
    cli = build_cli([*_base(tmp_path), "--trainer.logger", "false"], run=False)
    assert cli.trainer.logger is None


def _lasil_checkpoint(path: Path, **kw) -> Path:
    """A checkpoint file as LASILModule writes it (no training)."""
    from lasil_pyg.models.lasil_module import LASILModule

    m = LASILModule(**{"hidden": 16, "buffer_capacity": 5, **kw})
    ckpt = {"hyper_parameters": dict(m.hparams), "state_dict": m.state_dict()}
    m.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return path


def test_checkpoint_of_another_module_class_is_refused(tmp_path, capsys):
    from lasil_pyg.train_cli import check_checkpoint_matches

    path = _lasil_checkpoint(tmp_path / "lasil.ckpt", variant="bc")
    rl = {"class_path": "lasil_pyg.models.rl_module.RLModule", "init_args": {"hidden": 16}}
    with pytest.raises(ValueError, match="LASILModule, but the config builds.*RLModule"):
        check_checkpoint_matches(path, rl)
    same = {"class_path": "lasil_pyg.models.LASILModule",  # a re-export of the same class
            "init_args": {"variant": "bc", "hidden": 16, "n_past": 10}}
    check_checkpoint_matches(path, same)
    with pytest.raises(ValueError, match="model.hidden: checkpoint 16 vs config 32"):
        check_checkpoint_matches(path, {**same, "init_args": {"hidden": 32}})
    with pytest.raises(ValueError, match="data.n_past: checkpoint 10 vs config 8"):
        check_checkpoint_matches(path, {**same, "init_args": {"n_past": 8}})
    # an RL checkpoint (its module entry, LightningCLI's _class_path) given to a LASIL config
    rl_ckpt = tmp_path / "rl.ckpt"
    torch.save({"lasil_pyg": {"module": "rl", "variant": "marl", "model_format": 1},
                "hyper_parameters": {"_class_path": "lasil_pyg.models.rl_module.RLModule",
                                     "variant": "marl", "hidden": 16},
                "state_dict": {}}, rl_ckpt)
    rc = main(["fit", *_base(tmp_path), "--trainer.logger", "false", "--ckpt_path",
               str(rl_ckpt)])
    err = capsys.readouterr().err
    assert rc == 2 and "a checkpoint of lasil_pyg.models.rl_module.RLModule" in err
    assert not (tmp_path / "runs").exists()  # refused before anything was set up


def test_weights_only_false_is_refused(tmp_path, capsys):
    rc = main(["fit", *_base(tmp_path), "--trainer.logger", "false", "--weights_only", "false"])
    assert rc == 2 and "weights_only=True only" in capsys.readouterr().err


def _metrics(run_dir: Path) -> list[dict]:
    path = next(run_dir.glob("csv/version_*/metrics.csv"))
    return list(csv.DictReader(path.open()))


def _series(rows, key):
    return [float(r[key]) for r in rows if r.get(key)]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["demo_bc", "demo_lasil"])
def test_demo_configs_train_and_losses_go_down(cache_dir, tmp_path, name):
    cfg = str(CONFIGS[0].parent / f"{name}.yaml")
    runs = tmp_path / "runs"
    args = ["fit", "--config", cfg, "--data.cache_dir", str(cache_dir), "--run_root", str(runs),
            "--trainer.logger", "CSVLogger", "--trainer.max_steps", "60",
            "--trainer.val_check_interval", "30", "--trainer.log_every_n_steps", "2",
            "--model.lr", "0.002", *SMALL]
    assert main(args) == 0
    run = runs / name
    rows = _metrics(run)
    loss = _series(rows, "train/policy_nll")
    assert len(loss) >= 20
    assert sum(loss[-5:]) / 5 < sum(loss[:5]) / 5
    assert _series(rows, "val_closed/pos_rmse") and _series(rows, "grad_norm/policy")
    if name == "demo_lasil":
        assert _series(rows, "train/vae_learner_recon") and _series(rows, "rollout/seconds")
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert list(run.glob("csv/version_*/config.yaml"))
    ckpt = str(run / "checkpoints" / "last.ckpt")
    assert main(["validate", "--config", cfg, "--data.cache_dir", str(cache_dir),
                 "--run_root", str(runs), "--trainer.logger", "false", "--ckpt_path", ckpt,
                 *SMALL]) == 0
    assert main(["test", "--config", cfg, "--data.cache_dir", str(cache_dir),
                 "--run_root", str(runs), "--trainer.logger", "false", "--ckpt_path", ckpt,
                 *SMALL]) == 0
    other = "demo_lasil" if name == "demo_bc" else "demo_bc"
    rc = main(["fit", "--config", str(CONFIGS[0].parent / f"{other}.yaml"),
               "--data.cache_dir", str(cache_dir), "--run_root", str(tmp_path / "r2"),
               "--trainer.logger", "false", "--ckpt_path", ckpt, *SMALL])
    assert rc == 2  # a checkpoint of another variant: clear error, no training


@pytest.mark.slow
def test_wandb_offline_run_has_losses_metrics_figures(cache_dir, tmp_path):
    runs = tmp_path / "runs"
    cfg = str(CONFIGS[0].parent / "demo_lasil.yaml")
    env = {**os.environ, "WANDB_MODE": "offline"}
    proc = subprocess.run(
        [sys.executable, "-m", "lasil_pyg", "fit", "--config", cfg, "--data.cache_dir",
         str(cache_dir), "--run_root", str(runs), "--trainer.max_steps", "6",
         "--trainer.val_check_interval", "3", "--trainer.log_every_n_steps", "1", *SMALL],
        env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = next((runs / "demo_lasil" / "wandb").glob("offline-run-*"))
    data = next(run.glob("*.wandb")).read_bytes()
    for key in (b"train/loss", b"train/vae_learner_kl", b"grad_norm/policy",
                b"val_closed/pos_rmse", b"rollout/share", b"figures/trajectories"):
        assert key in data, key
    assert list(run.glob("files/media/images/**/*.png"))
    assert (runs / "demo_lasil" / "config.yaml").is_file()


@pytest.mark.slow
def test_resume_after_kill(cache_dir, tmp_path):
    runs = tmp_path / "runs"
    cfg = str(CONFIGS[0].parent / "demo_lasil.yaml")
    base = [sys.executable, "-m", "lasil_pyg", "fit", "--config", cfg, "--data.cache_dir",
            str(cache_dir), "--run_root", str(runs), "--trainer.logger", "CSVLogger",
            "--trainer.val_check_interval", "5", *SMALL]
    last = runs / "demo_lasil" / "checkpoints" / "last.ckpt"
    proc = subprocess.Popen(base + ["--trainer.max_steps", "100000"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while not last.is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
        time.sleep(1.0)  # let the write finish (saves are atomic renames in Lightning)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert last.is_file()
    killed = torch.load(last, weights_only=True)
    step = killed["global_step"]
    assert step > 0 and step % 5 == 0
    refills = killed["callbacks"]["LearnerRolloutCallback"]["n_refills"]
    rc = subprocess.run(base + ["--trainer.max_steps", str(step + 5), "--ckpt_path", "last"],
                        cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert rc.returncode == 0, rc.stderr[-3000:]
    resumed = torch.load(last, weights_only=True)
    assert resumed["global_step"] == step + 5
    opt = resumed["optimizer_states"][0]["state"]
    assert int(next(iter(opt.values()))["step"]) == step + 5
    assert resumed["callbacks"]["LearnerRolloutCallback"]["n_refills"] >= refills
