"""Issue 15, "validation that makes nonsense impossible to miss": caches, results, arguments.

- caches: :func:`lasil_pyg.data.cache.validate_period` names the period, field and first bad
  index of any out-of-range or inconsistent value (property-based over fields and indices),
  and runs on load; the manifest and the period folders must agree; ``prepare`` refuses
  files not named like pNEUMA recordings, a ``--test-days`` without a training day, and a
  file that mostly lies off the network (lat/lon swapped);
- results: :func:`lasil_pyg.metrics.overspeed_share` / ``peak_speed`` (hand-computed and
  against a brute-force loop), :func:`lasil_pyg.evaluate.method_flags` and the flagged table,
  the what-if refusal of a net that shares no edge;
- arguments: every numeric argument of the sub-commands is refused with one line, exit 2,
  as are degenerate LightningModule / DataModule constructor values.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_evaluate import grid_cache  # noqa: F401  (fixture: a cache on a SUMO grid net)

from lasil_pyg import metrics as M
from lasil_pyg import validation as V
from lasil_pyg.cli import main as cli_main
from lasil_pyg.data.cache import (
    MAX_PLAUSIBLE_SPEED_MS,
    Cache,
    CacheManifest,
    PeriodData,
    PeriodInfo,
)
from lasil_pyg.data.toy import make_toy_period

SETTINGS = settings(deadline=None, database=None, max_examples=60)

_TOY = make_toy_period(n_vehicles=12, n_total_steps=120, seed=4)[0]


def _copy(period: PeriodData) -> PeriodData:
    """A deep copy (writable arrays) of ``period``."""
    arrays = {k: np.array(getattr(period, k)) for k in (
        "track_id", "vtype", "first_step", "n_steps", "offset", "pos", "speed", "edge", "prog",
        "route_offset", "route_xy", "route_width", "route_edge")}
    return replace(period, **arrays)


# ============================================================================ helpers
@SETTINGS
@given(st.integers(-10**6, 10**6), st.integers(-50, 50), st.integers(0, 100))
def test_check_int_accepts_exactly_the_range(v, lo, width):
    hi = lo + width
    ok = lo <= v <= hi
    for form in (v, str(v), float(v)):
        if ok:
            assert V.check_int(form, lo, hi) == v
        else:
            with pytest.raises(ValueError, match=rf"must be an integer in \[{lo}, {hi}\]"):
                V.check_int(form, lo, hi)


@SETTINGS
@given(st.floats(allow_nan=True, allow_infinity=True), st.booleans())
def test_check_float_finite_and_bounded(x, lo_open):
    ok = math.isfinite(x) and (x > 0 if lo_open else x >= 0) and x <= 100.0
    if ok:
        assert V.check_float(x, 0.0, 100.0, lo_open) == x
    else:
        with pytest.raises(ValueError, match="must be a number"):
            V.check_float(x, 0.0, 100.0, lo_open)


@SETTINGS
@given(st.text(max_size=12))
def test_argparse_types_fail_only_with_argument_type_error(text):
    for fn in (V.positive_int, V.non_negative_int, V.seed, V.positive_float,
               V.non_negative_float, V.sim_seconds):
        try:
            value = fn(text)
        except argparse.ArgumentTypeError as err:
            assert "must be" in str(err)
        else:
            assert math.isfinite(float(value))


def test_require_names_the_argument():
    with pytest.raises(ValueError, match=r"^model\.hidden must be an integer >= 1, got 0$"):
        V.require_int(0, "model.hidden")
    with pytest.raises(ValueError, match=r"model\.lr must be a number > 0"):
        V.require_float(0.0, "model.lr", 0.0, lo_open=True)
    assert V.require_float(None, "data.crop_radius", 0.0, optional=True) is None
    with pytest.raises(ValueError, match="got True"):
        V.check_int(True, 0)
    with pytest.raises(ValueError):
        V.check_int(2.5, 0)


# ============================================================================ arguments
_SIM = ["simulate", "--cache", "c", "--period", "p", "--out", "o"]
_PREP = ["prepare", "--raw", "r", "--net", "n", "--out", "o"]
_BAD_ARGS = [
    (["evaluate", "--cache", "c", "--seeds", "0"], "--seeds"),
    (["evaluate", "--cache", "c", "--rollouts", "0"], "--rollouts"),
    (["evaluate", "--cache", "c", "--scenes", "-3"], "--scenes"),
    (["evaluate", "--cache", "c", "--long-seconds", "nan"], "--long-seconds"),
    (["evaluate", "--cache", "c", "--threads", "-1"], "--threads"),
    (["evaluate", "--cache", "c", "--device", "gpu0"], "--device"),
    (_SIM + ["--duration", "1e12"], "--duration"),
    (_SIM + ["--duration", "0"], "--duration"),
    (_SIM + ["--start", "-5"], "--start"),
    (_SIM + ["--goal-threshold", "0"], "--goal-threshold"),
    (_SIM + ["--seed", "-1"], "--seed"),
    (_SIM + ["--device", "cuda:7"] if not __import__("torch").cuda.is_available()
     else _SIM + ["--device", "cuda:99"], "--device"),
    (_PREP + ["--test-days", "-1"], "--test-days"),
    (_PREP + ["--workers", "0"], "--workers"),
    (_PREP + ["--max-off-network", "1.5"], "--max-off-network"),
    (["synth", "--days", "0"], "--days"),
    (["synth", "--periods-per-day", "0"], "--periods-per-day"),
    (["synth", "--period-minutes", "-1"], "--period-minutes"),
    (["synth", "--frame-dt", "inf"], "--frame-dt"),
    (["synth", "--seed", "abc"], "--seed"),
    (["synth", "--veh-per-hour", "0"], "--veh-per-hour"),
    (["synth", "--noise", "-0.1"], "--noise"),
    (["baseline", "sumo", "--cache", "c", "--seeds", "0"], "--seeds"),
    (["baseline", "sumo", "--cache", "c", "--calibration-steps", "0"], "--calibration-steps"),
    (["whatif", "--ckpt", "a", "--cache", "c", "--net", "n", "--seconds", "0"], "--seconds"),
    (["whatif", "--ckpt", "a", "--cache", "c", "--net", "n", "--seed", "1.5"], "--seed"),
    (["demo", "--threads", "-2"], "--threads"),
    (["demo", "--budget-min", "0"], "--budget-min"),
    (["stats", "raw", "--dt", "0"], "--dt"),
]


@pytest.mark.parametrize("argv,needle", _BAD_ARGS, ids=[" ".join(a[0][:1] + a[0][-2:])
                                                         for a in _BAD_ARGS])
def test_cli_arguments_are_validated_up_front(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written anywhere
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err  # one line, no usage block, no traceback
    assert f"argument {needle}: " in err, err
    assert not any(tmp_path.iterdir())


def _toy_sim_cache(root: Path, n_total_steps: int = 60) -> Path:
    sumolib = pytest.importorskip("sumolib")
    import subprocess

    period, _ = make_toy_period(n_vehicles=8, n_total_steps=n_total_steps, seed=2)
    period.save(root / "periods" / "toy")
    subprocess.run([sumolib.checkBinary("netgenerate"), "--grid", "--grid.number", "2",
                    "--grid.length", "400", "-o", str(root / "net.net.xml")], check=True,
                   capture_output=True)
    CacheManifest([PeriodInfo("toy", "d0", "test", "toy.csv", period.n_vehicles,
                              n_total_steps)], network="net.net.xml").save(root / "manifest.json")
    return root


def test_simulate_refuses_a_rollout_too_large_for_memory(tmp_path, capsys, monkeypatch):
    import lasil_pyg.sim.cli as sim_cli

    root = _toy_sim_cache(tmp_path / "cache")
    monkeypatch.setattr(sim_cli, "MAX_ROLLOUT_BYTES", 10_000)
    rc = cli_main(["simulate", "--cache", str(root), "--period", "toy", "--out",
                   str(tmp_path / "out"), "--duration", "3600", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--duration 3600 s" in err and "GiB" in err and "\n" not in err.strip()
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kwargs,needle", [
    ({"latent_dim": 0}, "model.latent_dim"), ({"hidden": 0}, "model.hidden"),
    ({"num_layers": 0}, "model.num_layers"), ({"lr": 0.0}, "model.lr"),
    ({"lr": -1e-3}, "model.lr"), ({"lr": float("nan")}, "model.lr"),
    ({"n_past": 1}, "model.n_past"), ({"n_future": 0}, "model.n_future"),
    ({"waypoint_spacing": 0.0}, "model.waypoint_spacing"), ({"radius": -1.0}, "model.radius"),
    ({"weight_decay": -0.1}, "model.weight_decay"), ({"seed": -1}, "model.seed"),
    ({"buffer_capacity": 0}, "model.buffer_capacity"),
    ({"learner_batch_size": 0}, "model.learner_batch_size"),
])
def test_module_refuses_degenerate_arguments(kwargs, needle):
    from lasil_pyg.models.lasil_module import LASILModule

    with pytest.raises(ValueError, match=rf"^{needle.replace('.', '[.]')} must be"):
        LASILModule(**{"hidden": 16, "latent_dim": 4, **kwargs})


@pytest.mark.parametrize("kwargs,needle", [
    ({"crop_radius": -1.0}, "data.crop_radius"), ({"crop_radius": 0.0}, "data.crop_radius"),
    ({"batch_size": 0}, "data.batch_size"), ({"max_agents": 0}, "data.max_agents"),
    ({"num_workers": -1}, "data.num_workers"), ({"train_stride": 0}, "data.train_stride"),
    ({"val_stride": 0}, "data.val_stride"), ({"val_max_scenes": 0}, "data.val_max_scenes"),
    ({"min_agents": 0}, "data.min_agents"),
])
def test_datamodule_refuses_degenerate_arguments(kwargs, needle, tmp_path):
    from lasil_pyg.datamodules.pneuma import PneumaDataModule

    with pytest.raises(ValueError, match=rf"^{needle.replace('.', '[.]')} must be"):
        PneumaDataModule(str(tmp_path), **kwargs)
    PneumaDataModule(str(tmp_path), crop_radius=None, max_agents=None)  # the defaults pass


def test_fit_reports_a_degenerate_model_argument_in_one_line(tmp_path, capsys):
    from lasil_pyg.train_cli import main as fit_main

    config = Path(__file__).parents[1] / "configs" / "demo_bc.yaml"
    rc = fit_main(["fit", "--config", str(config), "--data.cache_dir", str(tmp_path / "c"),
                   "--run_root", str(tmp_path / "runs"), "--run_name", "x",
                   "--trainer.logger", "CSVLogger", "--model.latent_dim", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "model.latent_dim must be an integer >= 1, got 0" in err
    assert "Traceback" not in err


def test_eval_config_refuses_zero_rollouts():
    from lasil_pyg.evaluate import EvalConfig

    with pytest.raises(ValueError, match="n_rollouts"):
        EvalConfig(n_rollouts=0)
    with pytest.raises(ValueError, match="long_s"):
        EvalConfig(long_s=1e12)


# ============================================================================ caches
def test_toy_period_is_valid():
    _copy(_TOY).validate()


_POINT_CORRUPTIONS = {
    "speed": [np.nan, np.inf, -0.5, MAX_PLAUSIBLE_SPEED_MS + 1.0, 134.0],
    "pos": [np.nan, np.inf],
    "edge": [-2, 2, 10**6],
    "prog": [-1, 10**6],
}
_ROUTE_CORRUPTIONS = {
    "route_xy": [np.nan, -np.inf],
    "route_width": [np.nan, -1.0],
    "route_edge": [-2, 2],
}


@SETTINGS
@given(st.data())
def test_point_and_route_corruption_names_field_and_first_index(data):
    """Any single bad value of a point or route field is found at its index."""
    table = data.draw(st.sampled_from([_POINT_CORRUPTIONS, _ROUTE_CORRUPTIONS]))
    name = data.draw(st.sampled_from(sorted(table)))
    value = data.draw(st.sampled_from(table[name]))
    p = _copy(_TOY)
    arr = getattr(p, name)
    i = data.draw(st.integers(0, len(arr) - 1))
    if arr.ndim == 2:
        arr[i, data.draw(st.integers(0, 1))] = value
    else:
        arr[i] = value
    with pytest.raises(ValueError) as exc:
        p.validate()
    msg = str(exc.value)
    assert msg.startswith("period 'toy': ") and f"field {name}[{i}]" in msg, msg
    owner = "route of vehicle" if table is _ROUTE_CORRUPTIONS else "(vehicle"
    assert owner in msg and "track" in msg


@pytest.mark.parametrize("mutate,needle", [
    (lambda p: p.n_steps.__setitem__(3, 0), "field n_steps[3] = 0"),
    (lambda p: p.first_step.__setitem__(2, -1), "field first_step[2] = -1"),
    (lambda p: p.first_step.__setitem__(1, 119), "field first_step[1] + n_steps[1]"),
    (lambda p: p.offset.__setitem__(4, p.offset[4] + 1), "field offset[4]"),
    (lambda p: p.offset.__setitem__(slice(None), 0), "field offset[1]"),
    (lambda p: p.vtype.__setitem__(5, 99), "field vtype[5] = 99"),
    (lambda p: p.track_id.__setitem__(6, p.track_id[2]), "field track_id[6]"),
    (lambda p: p.track_id.__setitem__(0, -4), "field track_id[0] = -4"),
    (lambda p: p.route_offset.__setitem__(0, 1), "field route_offset[0] = 1"),
    (lambda p: p.route_offset.__setitem__(3, p.route_offset[2]), "vehicle 2"),
    (lambda p: setattr(p, "dt", 0.0), "field dt must be a number > 0"),
    (lambda p: setattr(p, "dt", float("nan")), "field dt"),
    (lambda p: setattr(p, "route_ds", -1.0), "field route_ds"),
    (lambda p: setattr(p, "n_total_steps", -1), "field n_total_steps"),
    (lambda p: setattr(p, "speed", p.speed.astype(np.int32)), "field speed has dtype"),
    (lambda p: setattr(p, "edge", p.edge.astype(np.float32)), "field edge has dtype"),
    (lambda p: setattr(p, "pos", p.pos[:, :1]), "field pos must be [N, 2]"),
    (lambda p: setattr(p, "speed", p.speed[:-1]), "field speed has"),
    (lambda p: setattr(p, "route_width", p.route_width[:-1]), "field route_width has"),
])
def test_vehicle_and_scalar_corruption_is_named(mutate, needle):
    p = _copy(_TOY)
    mutate(p)
    with pytest.raises(ValueError, match="period 'toy'") as exc:
        p.validate()
    assert needle in str(exc.value), str(exc.value)


def test_period_id_must_be_a_plain_name():
    for bad in ("", "../x", "a/b", ".hidden"):
        p = _copy(_TOY)
        p.period_id = bad
        with pytest.raises(ValueError, match="plain folder name"):
            p.validate()


def _save_cache(root: Path, period: PeriodData, pid: str = "toy", **info) -> Path:
    replace(period, period_id=pid).save(root / "periods" / pid)
    (root / "network.net.xml").write_text('<net version="1.16"/>\n')
    fields = {"period_id": pid, "day": "20181024", "split": "test", "raw_file": f"{pid}.csv",
              "n_vehicles": period.n_vehicles, "n_total_steps": period.n_total_steps, **info}
    CacheManifest([PeriodInfo(**fields)], network="network.net.xml").save(
        root / "manifest.json")
    return root


def test_validation_runs_on_load_and_names_the_file(tmp_path):
    root = _save_cache(tmp_path / "c", _copy(_TOY))
    Cache(root).validate()
    speed = np.load(root / "periods" / "toy" / "speed.npy")
    speed[17] = np.nan
    np.save(root / "periods" / "toy" / "speed.npy", speed)
    with pytest.raises(ValueError) as exc:
        Cache(root).period("toy")
    msg = str(exc.value)
    assert str(root / "periods" / "toy") in msg and "field speed[17] = nan" in msg
    assert "prepare it again" in msg
    with pytest.raises(ValueError, match=r"speed\[17\]"):
        Cache(root).validate()


def test_load_refuses_object_arrays_and_broken_meta(tmp_path):
    root = _save_cache(tmp_path / "c", _copy(_TOY))
    d = root / "periods" / "toy"
    np.save(d / "prog.npy", np.array([object()] * 3), allow_pickle=True)
    with pytest.raises(ValueError, match=r"prog\.npy: field prog is not a readable"):
        PeriodData.load(d)
    _copy(_TOY).save(d)
    meta = json.loads((d / "meta.json").read_text())
    (d / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"meta\.json: not valid JSON"):
        PeriodData.load(d)
    del meta["dt"]
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"meta\.json: missing field\(s\) dt"):
        PeriodData.load(d)
    meta["dt"] = -0.4
    (d / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="field dt must be a number > 0"):
        PeriodData.load(d)


def test_period_must_match_its_folder_and_manifest(tmp_path):
    # a period copied into another period's folder
    root = _save_cache(tmp_path / "a", _copy(_TOY), pid="20181024_d1_0800_0830")
    other = replace(_copy(_TOY), period_id="20181024_d1_0830_0900")
    other.save(root / "periods" / "20181024_d1_0800_0830")
    with pytest.raises(ValueError, match="period_id '20181024_d1_0830_0900' differs from the "
                                         "manifest's '20181024_d1_0800_0830'"):
        Cache(root).period("20181024_d1_0800_0830")
    root = _save_cache(tmp_path / "b", _copy(_TOY), n_vehicles=_TOY.n_vehicles + 1)
    with pytest.raises(ValueError, match="n_vehicles"):
        Cache(root).period("toy")
    root = _save_cache(tmp_path / "c", _copy(_TOY), n_total_steps=999)
    with pytest.raises(ValueError, match="n_total_steps 120 differs"):
        Cache(root).period("toy")


@pytest.mark.parametrize("edit,needle", [
    (lambda m: m["periods"][0].update(split="tset"), "split 'tset' must be one of"),
    (lambda m: m["periods"].append(dict(m["periods"][0])), "listed twice"),
    (lambda m: m["periods"][0].update(period_id="../../etc"), "plain folder name"),
    (lambda m: m["periods"][0].update(n_vehicles=-1), "n_vehicles must be an integer >= 0"),
    (lambda m: m["periods"][0].update(colour="red"), "field periods"),
    (lambda m: m.update(dt=0), "field dt"),
    (lambda m: m.update(periods={}), "field periods must be a list"),
])
def test_manifest_is_validated_on_load(tmp_path, edit, needle):
    root = _save_cache(tmp_path / "c", _copy(_TOY))
    m = json.loads((root / "manifest.json").read_text())
    edit(m)
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match="manifest.json") as exc:
        Cache(root)
    assert needle in str(exc.value), str(exc.value)


# ============================================================================ prepare
def _raw_dir(tmp_path: Path, names: list[str]) -> tuple[Path, Path]:
    raw = tmp_path / "raw"
    raw.mkdir()
    for n in names:
        (raw / n).write_text("track_id; type; traveled_d; avg_speed; lat; lon; speed; "
                             "lon_acc; lat_acc; time\n")
    net = tmp_path / "net.net.xml"
    net.write_text('<net version="1.16"/>\n')
    return raw, net


@pytest.mark.parametrize("bad", ["data.csv", "20181024_d1_0830.csv", "20181324_d1_0830_0900.csv",
                                 "20181024_d1_0930_0900.csv"])
def test_prepare_refuses_files_not_named_like_recordings(tmp_path, bad):
    from lasil_pyg.data.prepare import prepare

    raw, net = _raw_dir(tmp_path, ["20181024_d1_0800_0830.csv", bad])
    with pytest.raises(ValueError, match=rf"{bad.replace('.', '[.]')}: .*rename the file"):
        prepare(raw, net, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_prepare_refuses_test_days_without_a_training_day(tmp_path, capsys):
    from lasil_pyg.data.prepare import prepare

    raw, net = _raw_dir(tmp_path, ["20181024_d1_0800_0830.csv", "20181025_d1_0800_0830.csv"])
    for td, needle in ((2, "--test-days 2: the raw files cover 2 recording day"),
                       (0, "--test-days must be an integer >= 1"),
                       (-1, "--test-days must be an integer >= 1")):
        with pytest.raises(ValueError, match=needle):
            prepare(raw, net, tmp_path / "out", test_days=td, progress=False)
    with pytest.raises(ValueError, match="--workers"):
        prepare(raw, net, tmp_path / "out", workers=0, progress=False)
    rc = cli_main(["prepare", "--raw", str(raw), "--net", str(net), "--out",
                   str(tmp_path / "out"), "--test-days", "5", "--no-progress"])
    assert rc == 2 and "--test-days 5" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


_DATE = st.sampled_from(["20181024", "20181029", "20181030", "20181101", "20181105"])
_NAME = st.builds(lambda d, drone, h: f"{d}_d{drone}_{h:02d}00_{h:02d}30", _DATE,
                  st.integers(1, 10), st.integers(7, 18))


@SETTINGS
@given(st.sets(_NAME, min_size=1, max_size=12), st.integers(1, 4), st.booleans())
def test_assign_splits_properties(stems, test_days, keep_first):
    from lasil_pyg.data.prepare import assign_splits

    days = sorted({s[:8] for s in stems})
    if test_days > max(len(days) - 1, 1):
        with pytest.raises(ValueError, match="--test-days"):
            assign_splits(sorted(stems), test_days, keep_first)
        return
    out = assign_splits(sorted(stems), test_days, keep_first)
    test_days_set = set(days[-test_days:])
    for s, (day, split) in out.items():
        assert day == s[:8]
        if day in test_days_set:
            assert split == "test"
        else:
            assert split in ("train", "excluded")
    excluded = {s for s, (_, split) in out.items() if split == "excluded"}
    if keep_first or len(days) == 1:
        assert not excluded
    else:  # the first period (earliest start) of the first day, all its drones
        def start(s: str) -> str:
            return s.split("_")[2]

        first = min(start(s) for s in stems if s[:8] == days[0])
        assert excluded == {s for s in stems if s[:8] == days[0] and start(s) == first}
    assert any(split == "test" for _, split in out.values())


@pytest.mark.slow
def test_prepare_refuses_swapped_lat_lon_and_caps_speeds(tiny_synth, tmp_path):
    from lasil_pyg.data.pneuma import read_pneuma_csv, write_pneuma_csv
    from lasil_pyg.data.prepare import prepare

    src = sorted((tiny_synth / "raw").glob("*.csv"))[1]
    tracks = read_pneuma_csv(src)
    raw = tmp_path / "raw"
    raw.mkdir()
    # two frames of the longest track at 160 km/h (one of them on the 0.4 s grid): a speed
    # no position step supports, capped to max_speed (40 m/s) and counted
    i = int(np.argmax(tracks.lengths))
    mid = int(tracks.offsets[i] + tracks.lengths[i] // 2)
    tracks.speed[mid:mid + 2] = 160.0
    write_pneuma_csv(raw / src.name, tracks)
    m = prepare(raw, tiny_synth / "network.net.xml", tmp_path / "ok", lights_from_net=True,
                progress=False)
    p = Cache(tmp_path / "ok").period(src.stem)
    assert float(np.max(p.speed)) <= 40.0
    assert m.dropped["speed_capped"] >= 1
    swapped = read_pneuma_csv(src)
    swapped.lat, swapped.lon = swapped.lon.copy(), swapped.lat.copy()
    write_pneuma_csv(raw / src.name, swapped)
    with pytest.raises(ValueError, match=r"lie off the network .*lat/lon are not swapped.*"
                                         r"0 % of its points lie inside"):
        prepare(raw, tiny_synth / "network.net.xml", tmp_path / "bad", lights_from_net=True,
                progress=False)
    assert not (tmp_path / "bad" / "periods" / src.stem).exists()


# ============================================================================ results
def test_overspeed_share_and_peak_hand_computed():
    nan = np.nan
    # agent 0: 1 m then 20 m per 0.4 s step (2.5 and 50 m/s); agent 1 only at t=0 and t=2
    pos = np.array([[[0.0, 0.0], [5.0, 5.0]],
                    [[1.0, 0.0], [nan, nan]],
                    [[21.0, 0.0], [5.0, 5.0]]])
    assert M.overspeed_share(pos) == 0.5
    assert M.peak_speed(pos) == pytest.approx(50.0)
    assert M.overspeed_share(pos, max_speed=60.0) == 0.0
    # K rollouts are differenced along time only: the jump between rollouts is not counted
    slow = np.stack([pos[:2], pos[:2]])  # [2, 2, 2, 2]: one 2.5 m/s transition each
    slow[1] += 1000.0
    assert M.overspeed_share(slow) == 0.0
    both = np.stack([pos, pos])
    assert M.overspeed_share(both) == 0.5
    assert math.isnan(M.overspeed_share(pos[:1])) and math.isnan(M.peak_speed(pos[:1]))
    assert math.isnan(M.overspeed_share(np.full((4, 3, 2), nan)))


@SETTINGS
@given(st.integers(1, 6), st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_overspeed_share_matches_a_loop(t, a, seed):
    rng = np.random.default_rng(seed)
    pos = rng.normal(0, 15.0, (t, a, 2))
    pos[rng.random((t, a)) < 0.2] = np.nan
    n = over = 0
    for i in range(t - 1):
        for j in range(a):
            if np.isfinite(pos[i, j]).all() and np.isfinite(pos[i + 1, j]).all():
                n += 1
                over += np.hypot(*(pos[i + 1, j] - pos[i, j])) / 0.4 > 40.0
    got = M.overspeed_share(pos)
    assert (math.isnan(got) and n == 0) or got == pytest.approx(over / n)


def _results(**long):
    base = {"short": {"pos_rmse": [1.0], "vel_rmse": [1.0], "min_ade": [1.0],
                      "offroad": [0.0], "overspeed": [0.0]},
            "long": {"density_rmse": [2.0], "speed_rmse": [1.0], "offroad": [0.0],
                     "nan_guard": [0.0], "overspeed": [0.0], "peak_speed": [12.0],
                     "no_entry": [0.0]}}
    base["long"].update(long)
    return base


def test_method_flags_and_flagged_table(tmp_path):
    from lasil_pyg import evaluate as ev

    assert ev.method_flags(_results()) == []
    bad = _results(nan_guard=[0.0, 3.0], overspeed=[0.034, 0.01], peak_speed=[134.0, 60.0])
    flags = ev.method_flags(bad)
    assert flags[0] == "NaN guard fired (3 events per test period)"
    assert flags[1] == "3.4 % of agent-steps faster than 40 m/s (peak 134 m/s)"
    assert ev.method_flags(_results(no_entry=[1.0])) == [
        "no vehicle entered in 100 % of the test periods"]
    assert ev.method_flags(_results(density_rmse=[float("nan")])) == [
        "no finite long-term density_rmse"]
    table = ev.results_table({"ok": _results(), "LASIL": bad})
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert rows[0].endswith("| flags |")
    assert rows[1].startswith("| ok |") and rows[1].endswith("| – |")
    assert rows[2].startswith("| LASIL |") and rows[2].endswith("| FLAGGED |")
    assert "- LASIL: NaN guard fired" in table and "- ok:" not in table
    assert "flags" not in ev.results_table({"ok": _results()}).split("\n\n")[1].splitlines()[0]
    ev.write_results({"ok": _results(), "LASIL": bad}, tmp_path, "t", synthetic=True)
    js = json.loads((tmp_path / "results.json").read_text())
    assert js["flags"]["ok"] == [] and len(js["flags"]["LASIL"]) == 2


def test_evaluation_flags_teleports_nan_guard_and_empty_runs(grid_cache):  # noqa: F811
    from lasil_pyg import evaluate as ev

    cache, net = grid_cache

    class _Ro:
        def __init__(self, steps, agents, pos, counters):
            self.steps, self.agents, self.pos, self.counters = steps, agents, pos, counters

    def teleporting(period, start, n, seed):
        steps = np.arange(start, start + n + 1)
        agents = np.arange(period.n_vehicles)
        pos = M.recorded_grid(period, steps, agents)
        pos[n // 2:, 0] += 500.0  # one agent jumps 500 m in one step
        return _Ro(steps, agents, pos, {"nan_guard": 2})

    def empty(period, start, n, seed):
        steps = np.arange(start, start + n + 1)
        agents = np.arange(period.n_vehicles)
        return _Ro(steps, agents, np.full((n + 1, len(agents), 2), np.nan), {})

    cfg = ev.EvalConfig(n_scenes=2, n_rollouts=2, short_s=8.0, long_s=40.0, extended=False)
    results, _ = ev.evaluate_methods(cache, {"jump": teleporting, "empty": empty}, net,
                                     "long", [0], cfg, log=None)
    jump = results["jump"]["long"]
    assert jump["nan_guard"] == [2.0] and 0 < jump["overspeed"][0] < 0.05
    assert jump["peak_speed"][0] > 1000.0 and jump["no_entry"] == [0.0]
    assert results["empty"]["long"]["no_entry"] == [1.0]
    flags = {k: ev.method_flags(r) for k, r in results.items()}
    assert any("NaN guard" in f for f in flags["jump"])
    assert any("faster than 40 m/s" in f for f in flags["jump"])
    assert any("no vehicle entered" in f for f in flags["empty"])
    table = ev.results_table(results)
    assert "| jump |" in table and "FLAGGED" in table


def test_whatif_refuses_a_net_sharing_no_edge_and_flags_rollouts():
    from lasil_pyg.whatif import rollout_flags, shared_edges

    class _Net:
        def __init__(self, ids):
            self.edge_ids = list(ids)
            self.edge_index = {e: i for i, e in enumerate(ids)}
            self.n_edges = len(ids)

    old = _Net(["a", "b", "c"])
    assert shared_edges(old, _Net(["c", "x"])).tolist() == [2, -1]
    with pytest.raises(ValueError, match=r"other\.net\.xml: shares no edge id"):
        shared_edges(old, _Net(["x", "y"]), "other.net.xml")

    class _Ro:
        pos = np.array([[[0.0, 0.0]], [[100.0, 0.0]]])
        counters = {"nan_guard": 1}

    flags = rollout_flags(_Ro(), "base")
    assert flags[0] == "base: NaN guard fired 1 times"
    assert "faster than 40 m/s (peak 250 m/s)" in flags[1]
    _Ro.pos = np.full((3, 2, 2), np.nan)
    _Ro.counters = {}
    assert rollout_flags(_Ro(), "new") == ["new: no vehicle entered"]
