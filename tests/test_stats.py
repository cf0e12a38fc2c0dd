"""``lasil-pyg stats`` on small hand-made raw and long-format files (hand-computed numbers)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from lasil_pyg import stats as S
from lasil_pyg.cli import main
from lasil_pyg.data.pneuma import PneumaTracks, write_pneuma_csv
from lasil_pyg.features import VEHICLE_TYPES

LAT0, LON0 = 37.98, 23.73
FRAME = 0.04


def _lon_of_x(x: np.ndarray) -> np.ndarray:
    """East offset (m) on the parallel LAT0 -> longitude, inverse of ``S.lonlat_to_local``."""
    s = np.sin(np.radians(LAT0))
    r_east = 6378137.0 / np.sqrt(1 - 6.69437999014e-3 * s * s) * np.cos(np.radians(LAT0))
    return LON0 + np.degrees(x / r_east)


def _motions() -> list[tuple[str, float, np.ndarray, np.ndarray]]:
    """(type, x0, t, x(t)) of four vehicles on one east-west line (one latitude)."""
    t20 = np.round(np.arange(501) * FRAME, 2)  # 0 .. 20 s at 0.04 s
    t10 = np.round(np.arange(251) * FRAME, 2)  # 0 .. 10 s
    return [
        ("Car", 0.0, t20, 10.0 * t20),                  # constant 10 m/s
        ("Motorcycle", 500.0, t20, np.zeros_like(t20)),  # standing still
        ("Taxi", 1000.0, t10, 0.5 * t10 ** 2),           # constant acceleration 1 m/s^2
        ("Heavy Vehicle", 1500.0, t10, t10 ** 3 / 6.0),  # constant jerk 1 m/s^3
    ]


def _write_raw(path: Path, motions=None) -> Path:
    from lasil_pyg.data.pneuma import vehicle_type_code

    motions = _motions() if motions is None else motions
    lens = [len(t) for _, _, t, _ in motions]
    offsets = np.concatenate([[0], np.cumsum(lens)])
    x = np.concatenate([x0 + x for _, x0, _, x in motions])
    tracks = PneumaTracks(
        track_id=np.arange(1, len(motions) + 1),
        vtype=[vehicle_type_code(name) for name, *_ in motions],
        traveled_d=np.zeros(len(motions)), avg_speed=np.zeros(len(motions)), offsets=offsets,
        lat=np.full(len(x), LAT0), lon=_lon_of_x(x), speed=np.zeros(len(x)),
        lon_acc=np.zeros(len(x)), lat_acc=np.zeros(len(x)),
        time=np.concatenate([t for _, _, t, _ in motions]))
    return write_pneuma_csv(path, tracks, decimals=None)  # exact positions


def _write_long(path: Path, with_type: bool = False) -> Path:
    rows = ["id,frame,lon,lat,v,a_x,a_y" + (",type" if with_type else "")]
    for i, (name, x0, t, x) in enumerate(_motions(), start=1):
        lon = _lon_of_x(x0 + x)
        for tt, lo in zip(t.tolist(), lon.tolist()):
            rows.append(f"{i},{tt!r},{lo!r},{LAT0!r},0,0,0" + (f",{name}" if with_type else ""))
    # rows of one id need not be contiguous nor in frame order
    body = rows[1:]
    body = body[::2] + body[1::2]
    path.write_text("\n".join([rows[0], *body]) + "\n")
    return path


@pytest.fixture
def raw_dir(tmp_path) -> Path:
    d = tmp_path / "raw"
    d.mkdir()
    _write_raw(d / "20181024_d1_0800_0805.csv")
    return d


def test_hand_computed_numbers(raw_dir):
    res = S.realism(S.load_kinematics(raw_dir))
    car, moto = res["by_type"]["car"], res["by_type"]["motorcycle"]
    taxi, heavy = res["by_type"]["taxi"], res["by_type"]["heavy_vehicle"]
    # constant 10 m/s: 50 speed samples of 10, no acceleration, 200 m in 20 s
    assert car["tracks"] == 1 and car["duration_p50_s"] == pytest.approx(20.0)
    for q in ("speed_p10", "speed_p50", "speed_p90", "speed_mean"):
        assert car[q] == pytest.approx(10.0, abs=1e-6)
    assert car["stopped_share"] == 0.0 and car["length_p50_m"] == pytest.approx(200.0, 1e-6)
    assert car["accel_std"] == pytest.approx(0.0, abs=1e-5)
    # standing still: every sample stopped
    assert moto["stopped_share"] == 1.0 and moto["speed_p90"] == pytest.approx(0.0, abs=1e-9)
    assert moto["length_p50_m"] == pytest.approx(0.0, abs=1e-9)
    # x = t^2/2: grid speeds t + 0.2 (the first, 0.2 m/s, is below 0.5), acceleration 1
    assert taxi["stopped_share"] == pytest.approx(1 / 25)
    assert taxi["speed_p50"] == pytest.approx(4.8 + 0.2, abs=1e-6)
    assert taxi["accel_std"] == pytest.approx(0.0, abs=1e-5)
    assert taxi["jerk_abs_p90"] == pytest.approx(0.0, abs=1e-4)
    # x = t^3/6: third differences give jerk 1 exactly
    assert heavy["jerk_abs_p50"] == pytest.approx(1.0, abs=1e-4)
    assert heavy["jerk_std"] == pytest.approx(0.0, abs=1e-4)
    ov = res["overall"]
    assert ov["files"] == 1 and ov["tracks"] == 4 and ov["frames"] == 2 * 501 + 2 * 251
    assert ov["frame_dt_s"] == pytest.approx(FRAME)
    # 50 (car) + 50 (moto) + 25 (taxi) + 25 (heavy) speed samples; stopped: 50 moto, 1 taxi,
    # heavy speeds (t+0.4)^3/6 - t^3/6)/0.4 below 0.5 for t = 0, 0.4, 0.8
    t = np.arange(25) * 0.4
    heavy_v = ((t + 0.4) ** 3 - t ** 3) / 6 / 0.4
    assert heavy["stopped_share"] == pytest.approx(np.mean(heavy_v < 0.5))
    assert ov["stopped_share"] == pytest.approx((50 + 1 + (heavy_v < 0.5).sum()) / 150)
    assert ov["hours"] == pytest.approx((20 + 20 + 10 + 10) / 3600)


def test_long_format_matches_raw(tmp_path, raw_dir):
    raw = S.realism(S.load_kinematics(raw_dir))
    long_untyped = S.realism(S.load_kinematics(_write_long(tmp_path / "long.csv")))
    assert list(long_untyped["by_type"]) == ["unknown"]
    typed = S.realism(S.load_kinematics(_write_long(tmp_path / "typed.csv", with_type=True)))
    assert set(typed["by_type"]) == set(raw["by_type"])
    for key in ("tracks", "speed_p50", "speed_p90", "stopped_share", "accel_std", "jerk_std",
                "length_mean_m"):
        assert long_untyped["overall"][key] == pytest.approx(raw["overall"][key], abs=1e-6)
        for t in raw["by_type"]:
            assert typed["by_type"][t][key] == pytest.approx(raw["by_type"][t][key], abs=1e-6)


def test_cli_side_by_side_and_json(tmp_path, raw_dir, capsys):
    other = tmp_path / "other"
    other.mkdir()
    _write_raw(other / "a.csv", _motions()[:1])  # the car alone
    _write_raw(other / "b.csv", _motions()[1:2])  # the motorcycle alone
    out = tmp_path / "j" / "stats.json"
    assert main(["stats", str(raw_dir), "--against", str(other), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "stopped share" in text and "-- motorcycle" in text and "other" in text
    doc = json.loads(out.read_text())
    assert list(doc) == [f"{tmp_path.name}/raw", "other"]
    o = doc["other"]["overall"]
    assert o["files"] == 2 and o["tracks"] == 2
    assert o["stopped_share"] == pytest.approx(0.5) and o["speed_p50"] == pytest.approx(5.0)
    assert "taxi" not in doc["other"]["by_type"]
    # a synth output folder is read from its raw/
    assert S.csv_files(raw_dir.parent) == sorted(raw_dir.glob("*.csv"))
    assert set(VEHICLE_TYPES) >= set(doc[f"{tmp_path.name}/raw"]["by_type"])


def test_short_tracks_and_stop_speed(tmp_path):
    t = np.round(np.arange(6) * FRAME, 2)  # 0.2 s: no 0.4 s step at all
    path = _write_raw(tmp_path / "s.csv", [("Car", 0.0, t, 3.0 * t),
                                           ("Bus", 100.0, np.round(np.arange(21) * FRAME, 2),
                                            0.3 * np.round(np.arange(21) * FRAME, 2))])
    kin = S.load_kinematics(path)
    res = S.realism(kin, stop_speed=0.2)
    assert res["by_type"]["car"]["tracks"] == 1
    assert np.isnan(res["by_type"]["car"]["speed_p50"])
    assert res["by_type"]["bus"]["stopped_share"] == 0.0  # 0.3 m/s is not below 0.2
    assert S.realism(kin)["by_type"]["bus"]["stopped_share"] == 1.0
    assert "-" in S.format_table({"s": res})


@pytest.mark.parametrize("case, message", [
    ("missing", "no such file or folder"),
    ("empty", "no *.csv files"),
    ("header", "not a pNEUMA file"),
    ("raw_line", "x.csv:3: "),
    ("long_value", ":3: field 3 (lon): not a number: 'abc'"),
    ("long_dup", "frame 0.04 of id 1 repeated"),
    ("long_lat", "field 4 (lat): 137.0 is not a WGS84 lat"),
])
def test_errors(tmp_path, capsys, case, message):
    d = tmp_path / "d"
    d.mkdir()
    if case == "missing":
        d = tmp_path / "nowhere"
    elif case == "header":
        (d / "x.csv").write_text("a,b,c\n1,2,3\n")
    elif case == "raw_line":
        p = _write_raw(d / "x.csv", _motions()[:2])
        lines = p.read_text().splitlines()
        lines[2] = lines[2].replace(";", "; oops;", 1)
        p.write_text("\n".join(lines) + "\n")
    elif case.startswith("long"):
        rows = ["id,frame,lon,lat,v", "1,0.0,23.73,37.98,0", "1,0.04,23.73,37.98,0"]
        if case == "long_value":
            rows[2] = "1,0.04,abc,37.98,0"
        elif case == "long_dup":
            rows.append("1,0.04,23.74,37.98,0")
        else:
            rows[2] = "1,0.04,23.73,137.0,0"
        (d / "x.csv").write_text("\n".join(rows) + "\n")
    assert main(["stats", str(d)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("lasil-pyg stats: error: ")
    with pytest.raises((ValueError, FileNotFoundError), match=re.escape(message)):
        S.load_kinematics(d)
