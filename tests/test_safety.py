"""Regression tests of issue 15's severe items: nothing lost, nothing executed, nothing stale.

1. ``synth`` / ``simulate`` / ``fit`` refuse to write over earlier results unless asked, and
   ``synth --overwrite`` never deletes an input.
2. The road-network disk cache cannot execute code (crafted pickles under the old and new
   names are ignored with a warning and rebuilt).
3. Checkpoints load with ``weights_only=True`` (crafted ``.ckpt`` refused, marker not written,
   also with ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1``).
4. ``prepare`` resumes only from identical inputs (raw content, network content, options),
   never writes over a synth folder's manifest, and manifests cannot point outside the cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from lasil_pyg.cli import main as cli_main
from lasil_pyg.roads import network as rn
from lasil_pyg.roads.network import RoadNetwork

SMALL = ["--data.crop_radius", "30", "--data.max_agents", "8", "--data.batch_size", "2",
         "--model.hidden", "32", "--trainer.enable_progress_bar", "false",
         "--trainer.limit_val_batches", "1"]
CONFIGS = Path(__file__).parents[1] / "configs"


@pytest.fixture(autouse=True)
def _private_net_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("LASIL_PYG_CACHE", str(tmp_path_factory.getbasetemp() / "safety_nc"))


class _Payload:
    """Unpickling this writes ``marker``: proof that a loader executed code from a file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


# ----------------------------------------------------------------------------- 1. data loss
def test_synth_refuses_non_empty_out_and_keeps_files(tmp_path, capsys):
    from lasil_pyg.synth import generate

    out = tmp_path / "ds"
    (out / "raw").mkdir(parents=True)
    mine = out / "raw" / "20181024_d1_0800_0830.csv"
    mine.write_text("my real data\n")
    with pytest.raises(FileExistsError, match="not empty.*--overwrite"):
        generate(preset="tiny", out=out, quiet=True)
    assert mine.read_text() == "my real data\n"
    assert cli_main(["synth", "--preset", "tiny", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert mine.is_file()


def test_synth_overwrite_never_deletes_an_input(tmp_path):
    from lasil_pyg.synth import generate

    out = tmp_path / "ds"
    (out / "sumo").mkdir(parents=True)
    routes = out / "sumo" / "my.rou.xml"
    routes.write_text("<routes/>\n")
    with pytest.raises(ValueError, match="--routes.*inside"):
        generate(preset="tiny", out=out, routes=routes, overwrite=True, quiet=True)
    assert routes.read_text() == "<routes/>\n"


@pytest.mark.slow
def test_synth_overwrite_replaces_only_its_own_outputs(tiny_synth, tmp_path):
    from lasil_pyg.synth import generate

    out = tmp_path / "again"
    shutil.copytree(tiny_synth, out)
    (out / "raw" / "stale_extra.csv").write_text("from an older run\n")
    (out / "notes.txt").write_text("keep me\n")
    generate(preset="tiny", out=out, seed=3, overwrite=True, quiet=True)
    assert (out / "notes.txt").read_text() == "keep me\n"  # not an output: kept
    assert not (out / "raw" / "stale_extra.csv").exists()  # raw/ replaced as a whole
    for f in sorted((tiny_synth / "raw").glob("*.csv")):
        assert (out / "raw" / f.name).read_bytes() == f.read_bytes()


def _toy_sim_cache(root: Path):
    sumolib = pytest.importorskip("sumolib")
    from lasil_pyg.data.cache import CacheManifest, PeriodInfo
    from lasil_pyg.data.toy import make_toy_period

    period, _ = make_toy_period(n_vehicles=8, n_total_steps=60, seed=2)
    period.save(root / "periods" / "toy")
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "2",
                    "--grid.length", "400", "-o", str(root / "net.net.xml")], check=True,
                   capture_output=True)
    CacheManifest([PeriodInfo("toy", "d0", "test", "toy.csv", period.n_vehicles, 60)],
                  network="net.net.xml").save(root / "manifest.json")
    return root


def test_simulate_refuses_non_empty_out(tmp_path):
    root = _toy_sim_cache(tmp_path / "cache")
    out = tmp_path / "out"
    out.mkdir()
    (out / "simulated.csv").write_text("previous run\n")
    args = ["simulate", "--cache", str(root), "--period", "toy", "--start", "4",
            "--duration", "4", "--out", str(out), "--policy", "cv", "--no-progress"]
    with pytest.raises(SystemExit, match="not empty.*--overwrite"):
        cli_main(args)
    assert (out / "simulated.csv").read_text() == "previous run\n"
    assert cli_main(args + ["--overwrite"]) == 0
    # the old export is gone, so nothing of the earlier run sits beside the new results
    assert sorted(p.name for p in out.iterdir()) == ["rollout.npz", "summary.json"]


@pytest.fixture(scope="module")
def toy_cache(tmp_path_factory) -> Path:
    from lasil_pyg.datamodules.pneuma import make_toy_cache

    return make_toy_cache(tmp_path_factory.mktemp("toycache"), n_train=2, n_test=1,
                          n_vehicles=16, n_total_steps=90)


@pytest.fixture(scope="module")
def trained(toy_cache, tmp_path_factory) -> Path:
    """A 2-step demo_bc run; returns its run folder."""
    from lasil_pyg.train_cli import main

    runs = tmp_path_factory.mktemp("runs")
    rc = main(["fit", "--config", str(CONFIGS / "demo_bc.yaml"), "--data.cache_dir",
               str(toy_cache), "--run_root", str(runs), "--trainer.logger", "false",
               "--trainer.max_steps", "2", *SMALL])
    assert rc == 0
    return runs / "demo_bc"


def _fit(toy_cache, run_root, *extra):
    from lasil_pyg.train_cli import main

    return main(["fit", "--config", str(CONFIGS / "demo_bc.yaml"), "--data.cache_dir",
                 str(toy_cache), "--run_root", str(run_root), "--trainer.logger", "false", *SMALL,
                 *extra])


@pytest.mark.slow
def test_fit_refuses_reused_run_name(toy_cache, tmp_path, capsys):
    runs = tmp_path / "runs"  # trained here, not copied: Lightning versions a moved last.ckpt
    assert _fit(toy_cache, runs, "--trainer.max_steps", "2") == 0
    last = runs / "demo_bc" / "checkpoints" / "last.ckpt"
    before = hashlib.sha256(last.read_bytes()).hexdigest()
    config_before = (runs / "demo_bc" / "config.yaml").read_text()
    assert _fit(toy_cache, runs, "--trainer.max_steps", "2", "--model.lr", "0.01") == 2
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--ckpt_path last" in err
    assert hashlib.sha256(last.read_bytes()).hexdigest() == before
    assert (runs / "demo_bc" / "config.yaml").read_text() == config_before
    # resuming is allowed (and goes through the weights_only=True path) ...
    assert _fit(toy_cache, runs, "--trainer.max_steps", "3", "--ckpt_path", "last",
                "--trainer.val_check_interval", "1") == 0
    assert torch.load(last, weights_only=True)["global_step"] == 3
    # ... and so is an explicit start-over, which leaves no checkpoint of the old run
    stale = runs / "demo_bc" / "checkpoints" / "epoch=99-step=999.ckpt"
    stale.write_bytes(last.read_bytes())
    assert _fit(toy_cache, runs, "--trainer.max_steps", "1", "--overwrite_run", "true",
                "--trainer.val_check_interval", "1") == 0
    assert not stale.exists()
    assert torch.load(last, weights_only=True)["global_step"] == 1


# ----------------------------------------------------------------------------- 2. net cache
@pytest.fixture(scope="module")
def grid_net(tmp_path_factory) -> Path:
    sumolib = pytest.importorskip("sumolib")
    out = tmp_path_factory.mktemp("net") / "grid.net.xml"
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "3",
                    "--grid.length", "100", "--tls.guess", "true", "-o", str(out)],
                   check=True, capture_output=True)
    return out


def _fresh_load(path: Path, monkeypatch) -> RoadNetwork:
    monkeypatch.setattr(rn, "_MEMO", {})
    return RoadNetwork.load(path)


def test_net_cache_never_unpickles(grid_net, tmp_path, monkeypatch):
    cdir = tmp_path / "nc"
    monkeypatch.setenv("LASIL_PYG_CACHE", str(cdir))
    cdir.mkdir()
    raw = grid_net.read_bytes()
    marker = tmp_path / "marker"
    payload = pickle.dumps({"version": 1, "key": "x", "data": _Payload(marker)})
    key = f"{hashlib.sha256(raw).hexdigest()}-{len(raw)}"
    # the old name (what lasil-pyg <= this fix read) and the new names
    old = cdir / f"roadnet-{hashlib.sha1(raw).hexdigest()}-{len(raw)}.pkl"
    new = cdir / f"roadnet-v2-{key}.npz"
    surf = cdir / f"roadsurf-v2-{key}.npz"
    for f in (old, new, surf):
        f.write_bytes(payload)
    with pytest.warns(UserWarning, match="ignoring unusable network cache"):
        net = _fresh_load(grid_net, monkeypatch)
        net.distance_to_road(np.zeros((1, 2)))  # builds (or loads) the surface
    assert not marker.exists()
    reference = RoadNetwork(rn._parse_net(grid_net), grid_net)
    assert net.edge_ids == reference.edge_ids
    np.testing.assert_array_equal(net.succ_idx, reference.succ_idx)
    # both rebuilt as plain npz archives that load without pickle
    for f in (new, surf):
        with np.load(f, allow_pickle=False) as z:
            assert "__header__" in z.files
    # an npz whose arrays are pickled objects is refused too (allow_pickle=False)
    with open(new, "wb") as fh:
        np.savez(fh, __header__=np.zeros(3, np.uint8),
                 edge_from=np.array([_Payload(marker)], dtype=object))
    with pytest.warns(UserWarning, match="ignoring unusable network cache"):
        _fresh_load(grid_net, monkeypatch)
    assert not marker.exists()


def test_net_cache_round_trip_and_validation(grid_net, tmp_path, monkeypatch):
    cdir = tmp_path / "nc"
    monkeypatch.setenv("LASIL_PYG_CACHE", str(cdir))
    first = _fresh_load(grid_net, monkeypatch)
    pts = np.random.default_rng(0).uniform(-20, 220, (300, 2))
    built = first.project_to_road(pts)
    files = sorted(p.name for p in cdir.iterdir())
    assert len(files) == 2 and all(f.endswith(".npz") for f in files)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a valid cache loads without any warning
        again = _fresh_load(grid_net, monkeypatch)
        np.testing.assert_array_equal(again.project_to_road(pts), built)
    assert again.tl_programs == first.tl_programs and again.geo == first.geo
    assert again.lane_ids == first.lane_ids
    np.testing.assert_array_equal(again.lane_shape[5], first.lane_shape[5])
    # a well-formed archive with inconsistent content (index out of range) is rebuilt
    path = next(cdir.glob("roadnet-*.npz"))
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["edge_from"] = arrays["edge_from"] + 10_000
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.warns(UserWarning, match="edge_from"):
        fixed = _fresh_load(grid_net, monkeypatch)
    np.testing.assert_array_equal(fixed.edge_from, first.edge_from)
    # a cache written for other content (foreign header key) is not used either
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    head = json.loads(arrays["__header__"].tobytes())
    head["key"] = "0" * 64 + "-1"
    arrays["__header__"] = np.frombuffer(json.dumps(head).encode(), np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.warns(UserWarning, match="does not match"):
        _fresh_load(grid_net, monkeypatch)


# ----------------------------------------------------------------------------- 3. checkpoints
@pytest.fixture
def crafted_ckpt(tmp_path) -> tuple[Path, Path]:
    marker = tmp_path / "marker"
    path = tmp_path / "crafted.ckpt"
    torch.save({"state_dict": {}, "lasil_pyg": {"variant": "bc"},
                "hyper_parameters": {"evil": _Payload(marker)}}, path)
    return path, marker


def test_crafted_payload_would_run_without_weights_only(crafted_ckpt):
    """Control: the crafted file really executes code under a full unpickle."""
    path, marker = crafted_ckpt
    torch.load(path, weights_only=False)
    assert marker.read_text() == "pwned"


@pytest.mark.parametrize("force_no_weights_only", [None, "1"])
def test_safe_load_refuses_crafted_checkpoint(crafted_ckpt, monkeypatch,
                                              force_no_weights_only):
    from lasil_pyg.checkpoints import CheckpointError, load_lasil_module, safe_torch_load

    if force_no_weights_only is None:
        monkeypatch.delenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", raising=False)
    else:
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", force_no_weights_only)
    path, marker = crafted_ckpt
    with pytest.raises(CheckpointError, match="refused to load.*weights_only=True"):
        safe_torch_load(path)
    with pytest.raises(CheckpointError, match="refused to load"):
        load_lasil_module(path)
    assert not marker.exists()


def test_safe_load_errors_name_the_file(tmp_path):
    from lasil_pyg.checkpoints import CheckpointError, load_lasil_module, safe_torch_load

    with pytest.raises(FileNotFoundError, match="nope.ckpt"):
        safe_torch_load(tmp_path / "nope.ckpt")
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="junk.ckpt: not a readable"):
        safe_torch_load(junk)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="not a lasil-pyg LASILModule checkpoint"):
        load_lasil_module(other)


@pytest.mark.slow
def test_real_checkpoint_loads_safely(trained, monkeypatch):
    from lasil_pyg.checkpoints import load_lasil_module
    from lasil_pyg.models.lasil_module import LASILModule

    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    last = trained / "checkpoints" / "last.ckpt"
    module = load_lasil_module(last, map_location="cpu")
    assert isinstance(module, LASILModule) and module.variant == "bc"
    ref = torch.load(last, weights_only=True)["state_dict"]
    for k, v in module.state_dict().items():
        torch.testing.assert_close(v, ref[k])


@pytest.mark.slow
def test_simulate_and_resume_refuse_crafted_checkpoint(crafted_ckpt, toy_cache, tmp_path,
                                                       monkeypatch, capsys):
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    path, marker = crafted_ckpt
    root = _toy_sim_cache(tmp_path / "cache")
    with pytest.raises(SystemExit, match="refused to load"):
        cli_main(["simulate", "--cache", str(root), "--period", "toy", "--duration", "4",
                  "--out", str(tmp_path / "sim"), "--ckpt", str(path), "--no-progress"])
    assert not marker.exists()
    # fit resume: an explicit --ckpt_path, and `last` found in the run folder
    assert _fit(toy_cache, tmp_path / "runs", "--ckpt_path", str(path)) == 2
    assert "refused to load" in capsys.readouterr().err
    ckdir = tmp_path / "runs2" / "demo_bc" / "checkpoints"
    ckdir.mkdir(parents=True)
    shutil.copy(path, ckdir / "last.ckpt")
    assert _fit(toy_cache, tmp_path / "runs2", "--ckpt_path", "last") == 2
    assert "refused to load" in capsys.readouterr().err
    assert not marker.exists()


def test_fit_refuses_weights_only_false(toy_cache, tmp_path, capsys):
    rc = _fit(toy_cache, tmp_path / "runs", "--ckpt_path", str(tmp_path / "x.ckpt"),
              "--weights_only", "false")
    assert rc != 0


# ----------------------------------------------------------------------------- 4. stale data
@pytest.fixture(scope="module")
def prepared(tiny_synth, tmp_path_factory) -> tuple[Path, Path]:
    """(synth copy, prepared cache) of the tiny synthetic dataset."""
    from lasil_pyg.data.prepare import prepare

    base = tmp_path_factory.mktemp("prep")
    ds = base / "ds"
    shutil.copytree(tiny_synth, ds)
    cache = base / "cache"
    prepare(ds / "raw", ds / "network.net.xml", cache, lights_from_net=True, progress=False)
    return ds, cache


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


@pytest.mark.slow
def test_prepare_resume_is_keyed_on_inputs(prepared, tmp_path):
    from lasil_pyg.data.prepare import prepare

    ds0, cache0 = prepared
    ds, cache = _copy(ds0, tmp_path / "ds"), _copy(cache0, tmp_path / "cache")
    raws = sorted((ds / "raw").glob("*.csv"))
    net = ds / "network.net.xml"
    stamps = {p.name: (p / "meta.json").stat().st_mtime_ns for p in (cache / "periods").iterdir()}
    prepare(ds / "raw", net, cache, lights_from_net=True, progress=False)  # same inputs: reuse
    assert stamps == {p.name: (p / "meta.json").stat().st_mtime_ns
                      for p in (cache / "periods").iterdir()}
    # another option
    with pytest.raises(ValueError, match="lights_from_net: cache True vs now False"):
        prepare(ds / "raw", net, cache, lights_from_net=False, progress=False)
    # another raw file content under the same name (and the same size)
    victim = raws[1]
    text = victim.read_bytes()
    i = text.rindex(b"2")
    victim.write_bytes(text[:i] + b"3" + text[i + 1:])
    with pytest.raises(ValueError, match=rf"{victim.stem}.*{victim.name}.*raw\.sha256"):
        prepare(ds / "raw", net, cache, lights_from_net=True, progress=False)
    victim.write_bytes(text)
    # another network of the same size (the old check compared sizes only)
    net_text = net.read_bytes()
    j = net_text.index(b'speed="') + len(b'speed="')
    changed = net_text[:j] + (b"1" if net_text[j:j + 1] != b"1" else b"2") + net_text[j + 1:]
    assert len(changed) == len(net_text)
    net.write_bytes(changed)
    copy_before = (cache / "network.net.xml").read_bytes()
    with pytest.raises(ValueError, match=r"network\.sha256"):
        prepare(ds / "raw", net, cache, lights_from_net=True, progress=False)
    assert (cache / "network.net.xml").read_bytes() == copy_before  # refused before writing
    net.write_bytes(net_text)
    # --overwrite redoes exactly the mismatched period
    victim.write_bytes(text[:i] + b"3" + text[i + 1:])
    prepare(ds / "raw", net, cache, lights_from_net=True, progress=False, overwrite=True)
    after = {p.name: (p / "meta.json").stat().st_mtime_ns for p in (cache / "periods").iterdir()}
    assert [k for k in stamps if after[k] != stamps[k]] == [victim.stem]
    summary = json.loads((cache / "periods" / victim.stem / "summary.json").read_text())
    assert summary["inputs"]["raw"]["sha256"] == hashlib.sha256(victim.read_bytes()).hexdigest()


@pytest.mark.slow
def test_prepare_refuses_old_cache_without_input_record(prepared, tmp_path):
    from lasil_pyg.data.prepare import prepare

    ds, cache0 = prepared
    cache = _copy(cache0, tmp_path / "cache")
    pid = sorted((cache / "periods").iterdir())[0]
    s = json.loads((pid / "summary.json").read_text())
    del s["inputs"]
    (pid / "summary.json").write_text(json.dumps(s))
    with pytest.raises(ValueError, match="no record of its inputs"):
        prepare(ds / "raw", ds / "network.net.xml", cache, lights_from_net=True,
                progress=False)


def test_prepare_out_onto_synth_folder_is_refused(tmp_path, capsys):
    ds = tmp_path / "ds"
    (ds / "raw").mkdir(parents=True)
    (ds / "raw" / "20181024_d1_0800_0801.csv").write_text("x\n")
    manifest = json.dumps({"format": "lasil-pyg synthetic pNEUMA", "version": 1})
    (ds / "manifest.json").write_text(manifest)
    net = _toy_sim_cache(tmp_path / "c") / "net.net.xml"
    from lasil_pyg.data.prepare import prepare

    with pytest.raises(FileExistsError, match="not a lasil-pyg cache manifest"):
        prepare(ds / "raw", net, ds, progress=False)
    assert (ds / "manifest.json").read_text() == manifest
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("keep\n")
    with pytest.raises(FileExistsError, match="not empty and not a lasil-pyg cache"):
        prepare(ds / "raw", net, other, progress=False)
    rc = cli_main(["prepare", "--raw", str(ds / "raw"), "--net", str(net), "--out", str(ds),
                   "--no-progress"])
    assert rc == 2 and "manifest.json" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["/etc/passwd", "../other/network.net.xml", "C:\\x.net.xml",
                                 "", "a/../../b.net.xml"])
def test_manifest_network_must_stay_inside_cache(tmp_path, bad):
    from lasil_pyg.data.cache import Cache, CacheManifest, PeriodInfo

    root = tmp_path / "c"
    root.mkdir()
    good = CacheManifest([PeriodInfo("a", "d", "train", "a.csv", 1, 10)],
                         network="network.net.xml")
    good.save(root / "manifest.json")
    raw = json.loads((root / "manifest.json").read_text())
    raw["network"] = bad
    (root / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="field network"):
        Cache(root)
    with pytest.raises(ValueError, match="field network"):
        CacheManifest([], network=bad).save(root / "m2.json")
    assert os.path.exists(root / "manifest.json")


# ----------------------------------------------------------------------------- clean errors
def test_user_errors_are_one_line_and_debug_shows_traceback(tmp_path, capsys):
    args = ["simulate", "--cache", str(tmp_path / "missing"), "--period", "p", "--out",
            str(tmp_path / "o"), "--policy", "cv"]
    assert cli_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lasil-pyg simulate: error:") and "missing" in err
    assert len(err.splitlines()) == 1
    with pytest.raises(FileNotFoundError):
        cli_main(["--debug", *args])
    with pytest.raises(FileNotFoundError):
        cli_main([*args, "--debug"])
