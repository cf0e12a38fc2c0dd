"""``lasil-pyg prepare`` end to end on the tiny synthetic preset: cache, resume, bad input."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lasil_pyg.data.cache import Cache, PeriodData
from lasil_pyg.data.pneuma import read_pneuma_csv, write_pneuma_csv
from lasil_pyg.data.prepare import FAULT_ENV, assign_splits, prepare

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from lasil_pyg.synth import generate

    return Path(generate("tiny", out=tmp_path_factory.mktemp("synth") / "tiny", seed=0,
                         quiet=True))


@pytest.fixture(scope="module")
def prepared(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "c"
    manifest = prepare(tiny / "raw", tiny / "network.net.xml", out, lights_from_net=True,
                       progress=False)
    return out, manifest


def test_cache_contents(tiny, prepared):
    out, manifest = prepared
    cache = Cache(out)
    raw = sorted(p.stem for p in (tiny / "raw").glob("*.csv"))
    assert cache.period_ids() == raw
    assert cache.network_path.is_file()
    assert manifest.extra["synthetic"] is True  # raw files came from `lasil-pyg synth`
    # first period of the first day excluded, last day is the test day
    assert manifest.split("excluded") == [raw[0]]
    assert set(manifest.split("test")) == {r for r in raw if r.startswith(raw[-1][:8])}
    from lasil_pyg.roads.network import RoadNetwork

    net = RoadNetwork.load(cache.network_path)
    for pid in raw:
        p = cache.period(pid)
        assert isinstance(p, PeriodData) and p.n_vehicles > 0
        # every route is connected, the point edges lie on it, prog is monotone
        for v in range(min(p.n_vehicles, 20)):
            r = p.route_edge[p.route_offset[v]:p.route_offset[v + 1]]
            runs = r[np.concatenate([[True], r[1:] != r[:-1]])]
            assert all(net.is_connected(a, b) for a, b in zip(runs[:-1], runs[1:]))
            sl = slice(p.offset[v], p.offset[v] + p.n_steps[v])
            assert set(p.edge[sl].tolist()) <= set(runs.tolist())
            assert (np.diff(p.prog[sl]) >= 0).all()
            assert (p.prog[sl] < p.route_length[v]).all()
            # the route passes close to the recorded points
            d = np.linalg.norm(p.route_xy[p.route_offset[v] + p.prog[sl]] - p.pos[sl], axis=1)
            assert np.median(d) < 5.0
        assert p.lights.has_light.any()
    assert manifest.extra["matching"]["edge_precision"] >= 0.9
    assert manifest.extra["matching"]["edge_recall"] >= 0.9


def _run_cli(args, env_extra=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "lasil_pyg", "prepare", *args,
                           "--no-progress"], capture_output=True, text=True, env=env)


def test_resume_after_interruption(tiny, tmp_path):
    raw = sorted((tiny / "raw").glob("*.csv"))
    out = tmp_path / "cache"
    args = ["--raw", str(tiny / "raw"), "--net", str(tiny / "network.net.xml"), "--out",
            str(out), "--lights-from-net"]
    # the worker dies while writing the third period
    victim = raw[2].stem
    proc = _run_cli(args, {FAULT_ENV: victim})
    assert proc.returncode == 17
    periods = out / "periods"
    done = {p.name for p in periods.iterdir()
            if (p / "meta.json").is_file() and not p.name.startswith(".")}
    assert done == {raw[0].stem, raw[1].stem}
    assert list(periods.glob(f".{victim}.tmp-*"))  # the half-written period is left there
    assert not (out / "manifest.json").exists()
    # also a directory without meta.json (older crash) must not count as done
    shutil.rmtree(periods / raw[1].stem)
    (periods / raw[1].stem).mkdir()
    (periods / raw[1].stem / "pos.npy").write_bytes(b"garbage")
    stamp = (periods / raw[0].stem / "meta.json").stat().st_mtime_ns
    proc = _run_cli(args)
    assert proc.returncode == 0, proc.stderr
    assert (periods / raw[0].stem / "meta.json").stat().st_mtime_ns == stamp  # not redone
    assert not list(periods.glob(".*.tmp-*"))
    cache = Cache(out)
    assert cache.period_ids() == [r.stem for r in raw]
    for r in raw:
        cache.period(r.stem).validate()


def test_bad_input(tiny, tmp_path):
    net = tiny / "network.net.xml"
    with pytest.raises(FileNotFoundError, match="network file not found"):
        prepare(tiny / "raw", tmp_path / "missing.net.xml", tmp_path / "c0", progress=False)
    with pytest.raises(FileNotFoundError, match="raw directory"):
        prepare(tmp_path / "nope", net, tmp_path / "c0", progress=False)
    proc = _run_cli(["--raw", str(tiny / "raw"), "--net", str(tmp_path / "x.net.xml"),
                     "--out", str(tmp_path / "c0")])
    assert proc.returncode == 2 and "network file not found" in proc.stderr

    raw_dir = tmp_path / "raw"
    raw_dir.mkdir()
    src = sorted((tiny / "raw").glob("*.csv"))[1]
    good = raw_dir / src.name
    shutil.copy(src, good)
    lines = good.read_text().splitlines()
    broken = lines[3].split("; ")
    broken[6] = "nan"  # lat of the first frame
    lines.insert(3, "; ".join(broken))
    good.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{good.name}:4"):
        prepare(raw_dir, net, tmp_path / "c1", strict=True, progress=False)
    # a second file whose tracks are all far away from the network (5 km north)
    tracks = read_pneuma_csv(src)
    tracks.lat = tracks.lat + 0.045
    off_name = src.name.replace("_0801_0802", "_0802_0803")
    write_pneuma_csv(raw_dir / off_name, tracks)
    # by default such a file is an error naming it and what to check (issue 15)
    with pytest.raises(ValueError, match=rf"{off_name}: \d+ of \d+ tracks .* off the network.*"
                                         r"lat/lon"):
        prepare(raw_dir, net, tmp_path / "c2", lights_from_net=True, keep_first_period=True,
                progress=False)
    m = prepare(raw_dir, net, tmp_path / "c2", lights_from_net=True, keep_first_period=True,
                progress=False, max_off_network=1.0)
    by_id = {p.period_id: p for p in m.periods}
    assert by_id[Path(off_name).stem].n_vehicles == 0
    assert m.dropped["off_network"] >= len(tracks) - m.dropped.get("too_short", 0) - 5
    assert sum(v for k, v in m.dropped.items() if k.startswith("bad_line:")) == 1
    summary = json.loads((tmp_path / "c2" / "periods" / good.stem / "summary.json").read_text())
    assert summary["n_vehicles"] > 0
    Cache(tmp_path / "c2").period(Path(off_name).stem).validate()


def test_jump_rule_and_splits(tiny, tmp_path):
    raw_dir = tmp_path / "raw"
    raw_dir.mkdir()
    src = sorted((tiny / "raw").glob("*.csv"))[1]
    tracks = read_pneuma_csv(src)
    # teleport the last third of the longest track 300 m east
    i = int(np.argmax(tracks.lengths))
    a, b = int(tracks.offsets[i]), int(tracks.offsets[i + 1])
    tracks.lon[a + 2 * (b - a) // 3:b] += 0.0034
    write_pneuma_csv(raw_dir / src.name, tracks)
    m = prepare(raw_dir, tiny / "network.net.xml", tmp_path / "c", lights_from_net=True,
                progress=False)
    assert m.dropped["jump"] == 1 and m.dropped["jump_points"] > 0
    p = Cache(tmp_path / "c").period(src.stem)
    v = int(np.flatnonzero(p.track_id == tracks.track_id[i])[0])
    step = np.linalg.norm(np.diff(p.pos[p.offset[v]:p.offset[v] + p.n_steps[v]], axis=0), axis=1)
    assert step.max() < 40.0 * 0.4

    s = assign_splits(["20181024_d1_0830_0900", "20181024_d2_0830_0900",
                       "20181024_d1_0900_0930", "20181029_d1_0830_0900"], test_days=1)
    assert s["20181024_d1_0830_0900"] == ("20181024", "excluded")
    assert s["20181024_d2_0830_0900"][1] == "excluded"
    assert s["20181024_d1_0900_0930"][1] == "train"
    assert s["20181029_d1_0830_0900"][1] == "test"


def test_follow_routes_runs_on_one_thread_and_restores_the_setting(monkeypatch):
    """The progress rule's many tiny tensor steps run on one intra-op thread (threads only
    spin on them), and the caller's thread setting comes back afterwards."""
    import torch

    from lasil_pyg.data.prepare import PrepareRules, _follow_routes
    from lasil_pyg.scene.gathers import RouteArrays

    seen = []
    follow = RouteArrays.follow

    def spy(self, *args, **kwargs):
        seen.append(torch.get_num_threads())
        return follow(self, *args, **kwargs)

    monkeypatch.setattr(RouteArrays, "follow", spy)

    route_xy = np.stack([np.arange(50, dtype=np.float32), np.zeros(50, np.float32)], 1)
    pos = np.array([[0.0, 0.5], [4.0, 0.5], [9.0, -0.5]], np.float32)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        prog = _follow_routes(pos, np.array([0]), np.array([0, 50]), route_xy,
                              np.full(50, 3.0, np.float32), np.zeros(50, np.int64),
                              np.array([0]), PrepareRules())
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    np.testing.assert_array_equal(prog, [0, 4, 9])
    assert seen == [1]
