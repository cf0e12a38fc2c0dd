"""``lasil-pyg synth`` on the tiny preset: layout, reader round trip, on-road, determinism."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from lasil_pyg.data.pneuma import parse_pneuma_filename, read_pneuma_csv
from lasil_pyg.features import VEHICLE_TYPES

pytestmark = pytest.mark.slow


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_manifest(tiny_synth):
    man = json.loads((tiny_synth / "manifest.json").read_text())
    assert man["seed"] == 3 and man["days"] == 2 and man["periods_per_day"] == 2
    files = sorted(p.name for p in (tiny_synth / "raw").glob("*.csv"))
    assert files == sorted(p["file"] for p in man["periods"]) and len(files) == 4
    dates = sorted({parse_pneuma_filename(f).date for f in files})
    assert dates == ["20181024", "20181025"]
    assert {p["split"] for p in man["periods"] if p["day"] == 2} == {"test"}
    assert {p["split"] for p in man["periods"] if p["day"] == 1} == {"train"}
    starts = sorted(p["sumo_time_at_file_start"] for p in man["periods"] if p["day"] == 1)
    assert starts[1] - starts[0] == pytest.approx(60.0)
    assert (tiny_synth / "network.net.xml").is_file()
    net = (tiny_synth / "network.net.xml").read_text()
    assert "+proj=utm +zone=34" in net and "<tlLogic" in net
    assert man["versions"]["sumo"] and man["population"]["pool"]
    for p in man["periods"]:
        c = p["sumo"]
        assert c["teleports"] == 0 and c["collisions"] == 0 and c["pending_at_end"] <= 2
        assert 10 <= c["mean_vehicles"] <= 80


def test_reader_reads_generator_output(tiny_synth):
    man = json.loads((tiny_synth / "manifest.json").read_text())
    for p in man["periods"]:
        tr = read_pneuma_csv(tiny_synth / "raw" / p["file"])
        assert len(tr) == p["n_tracks"] > 5 and tr.n_points == p["n_points"]
        assert tr.skipped == {} and tr.errors == []
        assert tr.time.min() >= 0 and tr.time.max() < p["duration_s"]
        steps = tr.time / 0.2
        assert np.allclose(steps, np.round(steps))
        assert np.all(np.abs(tr.lat - 37.98) < 0.05) and np.all(np.abs(tr.lon - 23.73) < 0.05)
        assert 0 <= tr.speed.min() and tr.speed.max() < 120
        gt = json.loads((tiny_synth / "ground_truth" / (p["file"][:-4] + ".routes.json"))
                        .read_text())
        assert gt["sumo_time_at_file_start"] == p["sumo_time_at_file_start"]
        assert set(gt["tracks"]) == {str(t) for t in tr.track_id}
        for t, v in zip(tr.track_id, tr.vtype):
            g = gt["tracks"][str(t)]
            assert g["type"] == VEHICLE_TYPES[v] and g["edges"]
            assert not any(e.startswith(":") for e in g["edges"])


def test_vehicles_on_road(tiny_synth):
    from lasil_pyg.roads.geo import GeoReference
    from lasil_pyg.synth.netgen import read_location

    net_file = tiny_synth / "network.net.xml"
    geo = GeoReference.from_location(read_location(net_file))
    man = json.loads((tiny_synth / "manifest.json").read_text())
    tr = read_pneuma_csv(tiny_synth / "raw" / man["periods"][1]["file"])
    x, y = geo.lonlat_to_xy(tr.lon, tr.lat)
    pts = np.stack([x, y], 1)
    try:
        from lasil_pyg.roads.network import RoadNetwork

        dist = RoadNetwork.load(net_file, use_cache=False).distance_to_road(pts)
    except (ImportError, AttributeError):
        import shapely
        import sumolib

        net = sumolib.net.readNet(str(net_file), withInternal=True)
        polys = [shapely.LineString(ln.getShape()).buffer(ln.getWidth() / 2)
                 for e in net.getEdges(withInternal=True) for ln in e.getLanes()
                 if len(ln.getShape()) >= 2]
        polys += [shapely.Polygon(n.getShape()) for n in net.getNodes()
                  if len(n.getShape()) >= 3]
        surface = shapely.union_all(polys)
        dist = shapely.distance(surface, shapely.points(pts))
    sigma = man["noise"]["sigma_m"]
    # noise (plus lat/lon rounding and the chord of a turn between 0.2 s steps)
    assert np.quantile(dist, 0.99) < 2 * sigma and dist.max() < 5 * sigma + 0.3


def test_deterministic(tiny_synth, tmp_path):
    from lasil_pyg.synth import generate

    again = generate(preset="tiny", out=tmp_path / "again", seed=3, quiet=True)
    assert _hashes(again) == _hashes(tiny_synth)
    other = generate(preset="tiny", out=tmp_path / "other", seed=4, days=2, quiet=True)
    assert _hashes(other)["raw/20181024_d1_0800_0801.csv"] != \
        _hashes(tiny_synth)["raw/20181024_d1_0800_0801.csv"]


def test_type_mix_and_layout_options(tmp_path):
    from lasil_pyg.synth import generate
    from lasil_pyg.synth.presets import PNEUMA_TYPE_MIX

    out = generate(preset="tiny", out=tmp_path / "mix", seed=5, days=3, periods_per_day=3,
                   period_minutes=2, test_days=2, veh_per_hour=3000, warmup_s=40, quiet=True)
    man = json.loads((out / "manifest.json").read_text())
    assert len(man["periods"]) == 9
    assert [p["split"] for p in man["periods"]] == ["train"] * 3 + ["test"] * 6
    names = [p["file"] for p in man["periods"][:3]]
    assert names == ["20181024_d1_0800_0802.csv", "20181024_d1_0802_0804.csv",
                     "20181024_d1_0804_0806.csv"]
    counts = np.zeros(len(VEHICLE_TYPES))
    for p in man["periods"]:
        gt = json.loads((out / "ground_truth" / (p["file"][:-4] + ".routes.json")).read_text())
        ids = {v["sumo_id"]: v["type"] for v in gt["tracks"].values()}
        for t in ids.values():
            counts[VEHICLE_TYPES.index(t)] += 1
    share = counts / counts.sum()
    want = np.array([PNEUMA_TYPE_MIX[t] for t in VEHICLE_TYPES])
    assert counts.sum() > 400
    assert np.all(np.abs(share - want) < 0.06), (share, want)


def test_bad_arguments(tmp_path):
    from lasil_pyg.synth import generate

    with pytest.raises(ValueError, match="whole number"):
        generate(preset="tiny", out=tmp_path / "x", period_minutes=1.5, quiet=True)
    with pytest.raises(ValueError, match="test-days"):
        generate(preset="tiny", out=tmp_path / "x", days=2, test_days=2, quiet=True)
    with pytest.raises(FileNotFoundError, match="--net"):
        generate(preset="net", out=tmp_path / "x", net=tmp_path / "nope.net.xml", quiet=True)
    with pytest.raises(ValueError, match="unknown preset"):
        generate(preset="village", out=tmp_path / "x", quiet=True)


def test_population_mixes_car_following_models():
    from lasil_pyg.synth import drivers as D

    pool = D.sample_population(np.random.default_rng(0), 12, 0.4)
    again = D.sample_population(np.random.default_rng(0), 12, 0.4)
    assert pool == again and len(pool) == 12 * len(VEHICLE_TYPES)
    counts = D.model_counts(pool)
    # quotas: car mix 0.3/0.25/0.2/0.15/0.1 of 12 -> 4/3/2/2/1 (largest remainder)
    assert counts["car"] == {"Krauss": 4, "W99": 3, "PWagner2009": 2, "BKerner": 2,
                             "Wiedemann": 1}
    for name in VEHICLE_TYPES:
        assert sum(counts[name].values()) == 12 and len(counts[name]) >= 3
    used = {a["carFollowModel"] for a in pool}
    assert used == set(D.CAR_FOLLOW_MODELS) and not used & D.IDM_FAMILY
    for a in pool:
        m = a["carFollowModel"]
        asl, tau = float(a["actionStepLength"]), float(a["tau"])
        assert tau >= asl + 0.4 - 1e-9
        if m in D.STEP_REACTION_MODELS:
            assert asl == 0.4
        assert ("sigma" in a) == (m in ("Krauss", "PWagner2009"))
        if m == "W99":
            assert a["cc1"] == a["tau"] and a["cc8"] == a["accel"] and "cc2" in a
        if m == "BKerner":
            assert "k" in a and "phi" in a
        if m == "PWagner2009":
            assert float(a["tauLast"]) >= 0.4 and float(a["apProb"]) >= 2.0
        assert "lcSigma" not in a
        assert a["laneChangeModel"] == "SL2015" and "lcSpeedGain" in a
        moto = a["class"] == "motorcycle"
        assert (a["latAlignment"] == "arbitrary") == moto
        assert (float(a["minGapLat"]) < 0.5) == moto
    # reaction times vary among the drivers that may react slower than every step
    assert len({a["actionStepLength"] for a in pool
                if a["carFollowModel"] not in D.STEP_REACTION_MODELS}) >= 2
    # aggressive drivers accelerate harder on average (correlated traits)
    z = np.array([float(a["style"]) for a in pool if a["class"] == "car"])
    acc = np.array([float(a["accel"]) for a in pool if a["class"] == "car"])
    assert np.corrcoef(z, acc)[0, 1] > 0
    with pytest.raises(ValueError, match="IDM"):
        D.assign_models(np.random.default_rng(0), {"IDM": 1.0}, 4)
    assert sorted(D.assign_models(np.random.default_rng(1), {"Krauss": 0.9, "W99": 0.1}, 3)) \
        == ["Krauss", "Krauss", "W99"]  # every model gets a member when the pool allows


def test_population_in_manifest_and_ground_truth(tiny_synth):
    from lasil_pyg.synth import drivers as D

    man = json.loads((tiny_synth / "manifest.json").read_text())
    pop = man["population"]
    model_of = {a["id"]: a["carFollowModel"] for a in pop["pool"]}
    assert pop["model_counts"] == D.model_counts(pop["pool"])
    assert pop["spec"]["car_following_models"] == list(D.CAR_FOLLOW_MODELS)
    assert len(set(model_of.values())) >= 3
    xml = (tiny_synth / "sumo" / "vtypes.add.xml").read_text()
    assert 'carFollowModel="W99"' in xml and "style=" not in xml and "class=" not in xml
    seen = set()
    for p in man["periods"]:
        gt = json.loads((tiny_synth / "ground_truth" / (p["file"][:-4] + ".routes.json"))
                        .read_text())
        for g in gt["tracks"].values():
            assert g["car_follow_model"] == model_of[g["sumo_type"]]
            seen.add(g["car_follow_model"])
    assert len(seen) >= 3


def _burst_run(tiny_synth, tmp_path, name: str, edge: str, nxt: str, n: int,
               vehicle_attrs: str) -> tuple[dict, dict]:
    """``n`` cars recorded entering ``edge`` (then ``nxt``) at once on the tiny town: one
    minute of given demand -> (SUMO counts of the period, ground-truth tracks by SUMO id)."""
    from lasil_pyg.synth import generate

    lines = ["<routes>"]
    for i in range(n):
        lines.append(f'  <vehicle id="{name}{i}" type="car" depart="{12.0 + 0.1 * i:.1f}" '
                     f'{vehicle_attrs} arrivalPos="5"><route edges="{edge} {nxt}"/></vehicle>')
    lines.append("</routes>")
    routes = tmp_path / f"{name}.rou.xml"
    routes.write_text("\n".join(lines) + "\n")
    out = generate(preset="tiny", out=tmp_path / name, seed=1,
                   net=tiny_synth / "network.net.xml", routes=routes, days=1, test_days=0,
                   periods_per_day=1, period_minutes=1, warmup_s=10.0, quiet=True)
    man = json.loads((out / "manifest.json").read_text())
    gt = json.loads((out / "ground_truth" / (man["periods"][0]["file"][:-4] + ".routes.json"))
                    .read_text())
    return man["periods"][0]["sumo"], {g["sumo_id"]: g for g in gt["tracks"].values()}


def test_blocked_entries_move_upstream(tiny_synth, tmp_path):
    """Given demand whose recorded entries overlap: every vehicle still enters, upstream of
    its recorded position when that was occupied, and the ground truth says by how much."""
    import sumolib

    net = sumolib.net.readNet(str(tiny_synth / "network.net.xml"))
    edge = max((e for e in net.getEdges() if e.getFunction() != "internal"
                and e.allows("passenger") and e.getOutgoing()), key=lambda e: e.getLength())
    nxt = next(iter(edge.getOutgoing())).getID()
    pos = edge.getLength() - 10.0
    # six cars recorded at the same place at the same time
    sumo, seen = _burst_run(tiny_synth, tmp_path, "q", edge.getID(), nxt, 6,
                            f'departPos="{pos:.1f}" departLane="free"')
    assert sumo["pending_at_end"] == 0 and sumo["moved_back"] >= 1
    assert set(seen) == {f"q{i}" for i in range(6)}
    moved = [g["moved_back_m"] for g in seen.values()]
    assert min(moved) == 0.0 and 0.0 < max(moved) <= pos
    assert all(g["depart_delay_s"] >= 0.0 for g in seen.values())


def test_blocked_entries_spread_to_feeder_edges(tiny_synth, tmp_path):
    """Recorded entries at the start of an edge that a burst of vehicles keeps occupied:
    the vehicles that cannot enter there are re-inserted on edges leading into it (prepended
    to their routes), every one still enters, and the ground truth names how far upstream
    and over how many prepended edges."""
    import sumolib

    from lasil_pyg.synth.generator import UPSTREAM_MAX_M

    net = sumolib.net.readNet(str(tiny_synth / "network.net.xml"))
    edge = next(e for e in sorted(net.getEdges(), key=lambda e: e.getID())
                if e.getFunction() != "internal" and e.allows("passenger")
                and e.getOutgoing() and e.getIncoming() and e.getLength() > 30.0)
    nxt = sorted(o.getID() for o in edge.getOutgoing())[0]
    feeders = {i.getID() for i in edge.getIncoming()}
    # twelve cars recorded entering at the start of the edge at once, from standstill
    sumo, seen = _burst_run(tiny_synth, tmp_path, "b", edge.getID(), nxt, 12,
                            'departPos="0" departSpeed="0" departLane="best"')
    assert sumo["pending_at_end"] == 0
    assert set(seen) == {f"b{i}" for i in range(12)}
    up = [g for g in seen.values() if g["upstream_edges"] > 0]
    assert up, "no vehicle was moved onto a feeder edge"
    for g in up:
        assert g["edges"][0] in feeders or g["upstream_edges"] > 1
        assert 0.0 < g["moved_back_m"] <= UPSTREAM_MAX_M + net.getEdge(g["edges"][0]).getLength()
        assert edge.getID() in g["edges"]
    assert all(g["upstream_edges"] == 0 for g in seen.values() if g["moved_back_m"] == 0.0)


def test_thinned_demand_and_slower_drivers(tmp_path):
    """The downtown preset's two knobs: recorded demand kept with a seeded share, desired-speed
    factors scaled (mean and bounds)."""
    import re

    from lasil_pyg.synth import drivers as D
    from lasil_pyg.synth.demand import prepare_routes
    from lasil_pyg.synth.presets import PRESETS

    src = tmp_path / "r.rou.xml"
    src.write_text("<routes>\n" + "".join(
        f'  <vehicle id="v{i}" type="car" depart="{i}" departPos="0"><route edges="a b"/>'
        "</vehicle>\n" for i in range(400)) + "</routes>\n")
    full = prepare_routes(src, tmp_path / "full.rou.xml")
    assert full["n_vehicles"] == 400 and full["dropped"] == 0
    a = prepare_routes(src, tmp_path / "a.rou.xml", 0.6, np.random.default_rng(5))
    b = prepare_routes(src, tmp_path / "b.rou.xml", 0.6, np.random.default_rng(5))
    assert a == b and (tmp_path / "a.rou.xml").read_bytes() == (tmp_path / "b.rou.xml").read_bytes()
    assert 200 < a["n_vehicles"] < 280 and a["n_vehicles"] + a["dropped"] == 400
    with pytest.raises(ValueError, match="keep_share"):
        prepare_routes(src, tmp_path / "c.rou.xml", 0.0)
    # a rate cap: 400 vehicles in 399 s (3,609/h) capped at 1,000/h keep about 28 %
    capped = prepare_routes(src, tmp_path / "d.rou.xml", 1.0, np.random.default_rng(5),
                            max_per_hour=1000.0)
    assert capped["keep_share"] == pytest.approx(1000.0 * 399 / 3600 / 400)
    assert 80 < capped["n_vehicles"] < 145
    assert prepare_routes(src, tmp_path / "e.rou.xml", max_per_hour=1e6)["dropped"] == 0
    base = D.sample_population(np.random.default_rng(0), 4, 0.4)
    slow = D.sample_population(np.random.default_rng(0), 4, 0.4, speed_scale=0.75)

    def factors(pool):
        return np.array([[float(x) for x in re.findall(r"[\d.]+", a["speedFactor"])]
                         for a in pool])

    assert np.allclose(factors(slow), 0.75 * factors(base), atol=2e-3)
    assert [a["accel"] for a in slow] == [a["accel"] for a in base]  # nothing else changes
    with pytest.raises(ValueError, match="speed_scale"):
        D.sample_population(np.random.default_rng(0), 4, 0.4, speed_scale=0.0)
    dt = PRESETS["downtown"]
    assert dt.grid is None and dt.demand_max_per_hour > 0 and 0 < dt.speed_scale < 1
    town = PRESETS["town"]
    assert (town.demand_share, town.demand_max_per_hour, town.speed_scale) == (1.0, None, 1.0)
