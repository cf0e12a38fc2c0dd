"""Raw pNEUMA reader/writer, resampling and file names (no ../shared data)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lasil_pyg.data.pneuma import (
    HEADER,
    PneumaTracks,
    parse_pneuma_filename,
    pneuma_filename,
    read_pneuma_csv,
    resample_track,
    resample_tracks,
    tracks_to_xy,
    vehicle_type_code,
    write_pneuma_csv,
)

HEAD = "; ".join(HEADER) + "\n"


def _read_numbers(path, strict=True):
    """Parser tests with arbitrary numbers: no range checks, no splits at time gaps."""
    return read_pneuma_csv(path, strict=strict, max_gap=None, check_ranges=False)


def _random_tracks(n=7, seed=0) -> PneumaTracks:
    rng = np.random.default_rng(seed)
    lens = rng.integers(1, 60, n)
    offsets = np.concatenate([[0], np.cumsum(lens)])
    start = rng.integers(0, 500, n)
    time = np.concatenate([(s + np.arange(k)) * 0.04 for s, k in zip(start, lens)])
    p = offsets[-1]
    return PneumaTracks(
        track_id=np.arange(1, n + 1) * 3, vtype=rng.integers(0, 6, n),
        traveled_d=rng.uniform(0, 500, n), avg_speed=rng.uniform(0, 50, n), offsets=offsets,
        lat=37.98 + rng.normal(0, 0.003, p), lon=23.73 + rng.normal(0, 0.003, p),
        speed=rng.uniform(0, 60, p), lon_acc=rng.normal(0, 1, p), lat_acc=rng.normal(0, 1, p),
        time=time,
    )


def _line(tid, typ, frames, sep="; ", trailing=True):
    s = sep.join([str(tid), typ, "12.5", "30.1"] + [str(v) for v in frames])
    return s + (sep if trailing else "") + "\n"


def _frames(n, t0=0.0):
    out = []
    for k in range(n):
        out += [37.977391, 23.737688, 4.9178, 0.0518, -0.0299, round(t0 + 0.04 * k, 2)]
    return out


def test_round_trip_exact(tmp_path):
    tr = _random_tracks()
    f1 = write_pneuma_csv(tmp_path / "a.csv", tr)
    r1 = read_pneuma_csv(f1)
    assert len(r1) == len(tr) and np.array_equal(r1.offsets, tr.offsets)
    assert np.array_equal(r1.track_id, tr.track_id) and np.array_equal(r1.vtype, tr.vtype)
    np.testing.assert_allclose(r1.lat, tr.lat, atol=5e-7)
    np.testing.assert_allclose(r1.time, tr.time, atol=5e-3)
    r2 = read_pneuma_csv(write_pneuma_csv(tmp_path / "b.csv", r1))
    assert r2.equals(r1)
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    # exact (shortest repr) mode reproduces arbitrary floats bit for bit
    r3 = read_pneuma_csv(write_pneuma_csv(tmp_path / "c.csv", tr, decimals=None))
    assert r3.equals(tr)
    assert r1.skipped == {} and r1.errors == []


def test_header_and_separators(tmp_path):
    text = (tmp_path / "x.csv")
    text.write_text("track_id;type;traveled_d;avg_speed;lat;lon;speed;lon_acc;lat_acc;time;\n"
                    + _line(1, " Car", _frames(3), sep=";", trailing=False)
                    + _line(2, "Medium Vehicle", _frames(2, 1.0), sep=" ;  ")
                    + "\n")
    tr = read_pneuma_csv(text)
    assert list(tr.track_id) == [1, 2] and list(tr.vtype) == [0, 4]
    assert list(tr.lengths) == [3, 2]
    assert tr.track(1)["type"] == "medium_vehicle"
    assert vehicle_type_code("HeavyVehicle") == 5 and vehicle_type_code("Heavy Vehicle") == 5


def test_times_exact(tmp_path):
    times = ["0.04", "1234.56", "0.1", "0.30000000000000004", "1e3"]
    frames = []
    for t in times:
        frames += ["37.9", "23.7", "1", "0", "0", t]
    (tmp_path / "t.csv").write_text(HEAD + "; ".join(["5", "Taxi", "1", "2", *frames]) + "\n")
    with pytest.raises(ValueError, match="time"):  # 1234.56 then 0.1 goes backwards
        read_pneuma_csv(tmp_path / "t.csv")
    times = ["0.04", "0.1", "0.30000000000000004", "123.45678901234", "1e3"]
    frames = []
    for t in times:
        frames += ["37.9", "23.7", "1", "0", "0", t]
    (tmp_path / "t.csv").write_text(HEAD + "; ".join(["5", "Taxi", "1", "2", *frames]) + "\n")
    tr = read_pneuma_csv(tmp_path / "t.csv")
    assert tr.time.tolist() == [float(t) for t in times]


@pytest.mark.parametrize("body, line, needle", [
    ("track_id; type; traveled_d; avg_speed; lat; lon; speed; lon_acc; lat_acc\n", 1, "header"),
    ("track_id; kind; traveled_d; avg_speed; lat; lon; speed; lon_acc; lat_acc; time\n", 1,
     "field 2"),
])
def test_bad_header(tmp_path, body, line, needle):
    f = tmp_path / "h.csv"
    f.write_text(body + _line(1, "Car", _frames(2)))
    with pytest.raises(ValueError, match=rf"h\.csv:{line}: .*{needle}"):
        read_pneuma_csv(f)
    with pytest.raises(ValueError):  # a wrong header is fatal in both modes
        read_pneuma_csv(f, strict=False)


BAD_LINES = {
    "field_count": (_line(9, "Car", _frames(2)[:-2]), "cut short"),
    "non_numeric": (_line(9, "Car", _frames(2)).replace("4.9178", "4.9x", 1), "field 7 .speed"),
    "non_finite": (_line(9, "Car", _frames(2)).replace("0.0518", "nan", 1), "field 8 .lon_acc"),
    "time_not_increasing": (_line(9, "Car", _frames(2)[:-1] + [0.0]), "time"),
    "unknown_type": (_line(9, "Tram", _frames(2)), "unknown vehicle type"),
    "duplicate_track_id": (_line(1, "Car", _frames(2)), "already used on line 2"),
    "empty": (_line(9, "Car", _frames(1)).replace("4.9178", "", 1), "empty field"),
    "bad_id": (_line("9a", "Car", _frames(1)), "track_id"),
    "no_frames": ("9; Car; 1.0; 2.0; \n", "multiple of 6"),
}


@pytest.mark.parametrize("case", sorted(BAD_LINES))
def test_malformed_names_file_line_field(tmp_path, case):
    bad, needle = BAD_LINES[case]
    f = tmp_path / "m.csv"
    f.write_text(HEAD + _line(1, "Car", _frames(3)) + bad + _line(2, "Bus", _frames(2)))
    with pytest.raises(ValueError, match=rf"m\.csv:3: .*{needle}"):
        read_pneuma_csv(f)
    tr = read_pneuma_csv(f, strict=False)
    assert list(tr.track_id) == [1, 2]
    assert sum(tr.skipped.values()) == 1 and len(tr.errors) == 1
    assert tr.errors[0].startswith(f"{f}:3: ")


def test_non_strict_counts_and_pedestrians(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text(HEAD + _line(1, "Car", _frames(3)) + _line(2, "Pedestrian", _frames(3))
                 + _line(3, "Bicycle", _frames(2)) + _line(4, "Tram", _frames(2))
                 + _line(5, "Car", _frames(2)[:-1]) + _line(6, "Motorcycle", _frames(2))
                 + _line(7, "Bicycle", _frames(2)))
    with pytest.raises(ValueError, match=r"p\.csv:5: .*Tram"):
        read_pneuma_csv(f)
    tr = read_pneuma_csv(f, strict=False)
    assert list(tr.track_id) == [1, 6] and list(tr.vtype) == [0, 2]
    assert tr.skipped == {"pedestrian": 1, "bicycle": 2, "unknown_type": 1, "field_count": 1}
    assert len(tr.errors) == 2
    # pedestrians/bicycles are skipped (counted) also in strict mode
    g = tmp_path / "q.csv"
    g.write_text(HEAD + _line(1, "Car", _frames(3)) + _line(2, "Pedestrian", _frames(3)))
    tq = read_pneuma_csv(g)
    assert len(tq) == 1 and tq.skipped == {"pedestrian": 1} and tq.errors == []


def test_select_and_track():
    tr = _random_tracks(6, seed=3)
    sub = tr.select(np.array([True, False, True, False, False, True]))
    assert list(sub.track_id) == [tr.track_id[0], tr.track_id[2], tr.track_id[5]]
    for j, i in enumerate([0, 2, 5]):
        assert np.array_equal(sub.track(j)["time"], tr.track(i)["time"])
        assert np.array_equal(sub.track(j)["lat"], tr.track(i)["lat"])


def test_resample_track_grid():
    t = np.array([0.02, 0.5, 1.0, 1.21])
    x = np.array([0.0, 4.8, 9.8, 11.9])
    steps, xs, ys = resample_track(t, x, 2 * x, dt=0.4)
    assert steps.tolist() == [1, 2, 3]
    np.testing.assert_allclose(xs, np.interp(steps * 0.4, t, x))
    np.testing.assert_allclose(ys, 2 * xs)
    # grid times hit exactly despite float noise (3 * 0.4 = 1.2000000000000002)
    s2, x2, _ = resample_track(np.array([0.4, 1.2]), np.array([1.0, 3.0]), np.zeros(2))
    assert s2.tolist() == [1, 2, 3] and np.allclose(x2, [1, 2, 3])
    assert len(resample_track(np.array([0.5, 0.7]), np.zeros(2), np.zeros(2))[0]) == 0


def test_resample_tracks_matches_single():
    tr = _random_tracks(9, seed=5)
    vals = np.stack([tr.lat, tr.lon], 1)
    off, steps, out = resample_tracks(tr.offsets, tr.time, vals, dt=0.4)
    for i in range(len(tr)):
        a, b = tr.offsets[i], tr.offsets[i + 1]
        s, x, y = resample_track(tr.time[a:b], vals[a:b, 0], vals[a:b, 1], 0.4)
        assert np.array_equal(steps[off[i]:off[i + 1]], s)
        np.testing.assert_allclose(out[off[i]:off[i + 1], 0], x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(out[off[i]:off[i + 1], 1], y, rtol=0, atol=1e-9)


def test_tracks_to_xy():
    class Geo:
        def lonlat_to_xy(self, lon, lat):
            return lon * 2, lat * 3

    tr = _random_tracks(2)
    x, y = tracks_to_xy(tr, Geo())
    assert np.array_equal(x, tr.lon * 2) and np.array_equal(y, tr.lat * 3)


def test_filenames():
    assert parse_pneuma_filename("20181024_d1_0830_0900.csv") == ("20181024", 1, "0830", "0900")
    assert parse_pneuma_filename("/a/b/20181101_d10_1000_1030.csv").drone == 10
    assert pneuma_filename("20181024", 2, "0800", "0805") == "20181024_d2_0800_0805.csv"
    for bad in ("data.csv", "20181024_1_0830_0900.csv", "20181324_d1_0830_0900.csv",
                "20181024_d1_0930_0900.csv", "20181024_d1_2460_2500.csv"):
        with pytest.raises(ValueError, match="pNEUMA file name|invalid|not after"):
            parse_pneuma_filename(bad)


# ----------------------------------------------------------- vectorised fast path vs exact path

def _exact_frames(path) -> list[np.ndarray]:
    """Reference: the exact per-line parser (float()/np.fromstring) on every data line."""
    from lasil_pyg.data.pneuma import _parse_line

    with open(path, encoding="utf-8", newline="") as fh:
        lines = fh.read().splitlines()[1:]
    return [_parse_line(ln)[4] for ln in lines if ln.strip()]


def _numpy_tiers(monkeypatch):
    """Tests of the numpy decoders' own tiers: the compiled kernel off (it would take their
    lines first; tests/test_pneuma_kernel.py compares both)."""
    from lasil_pyg.data.pneuma import PURE_READER_ENV

    monkeypatch.setenv(PURE_READER_ENV, "1")


def _assert_bits_equal(tr: PneumaTracks, frames: list[np.ndarray]):
    ref = np.concatenate(frames)
    got = np.stack([getattr(tr, n) for n in HEADER[4:]], axis=1)
    assert got.shape == ref.shape
    # int64 views: also tells -0.0 from 0.0
    assert np.array_equal(got.view(np.int64), ref.view(np.int64))


def _tricky_values(rng, n):
    """Texts of numbers: fixed decimals, negatives, -0.0000, integers, long and odd forms."""
    pool = ["-0.0000", "0", "-0", "007", "0.0", "-0.5", "12", "-12", "9007199254740992",
            "999999999999999", "-99999999999999.9", "0.30000000000000004", "1e3", "-2.5E-3",
            "123456789.123456789", "37.977391", "23.737688"]
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.1:
            out.append(pool[rng.integers(len(pool))])
        else:
            x = rng.normal(0, 10.0 ** rng.integers(-3, 6))
            out.append(f"{x:.{rng.integers(0, 10)}f}")
    return out


def test_fast_path_bit_identical_to_exact_parser(tmp_path, monkeypatch):
    import lasil_pyg.data.pneuma as pn

    _numpy_tiers(monkeypatch)
    monkeypatch.setattr(pn, "_BATCH_BYTES", 2000)  # many batches, lines across their edges
    slow = []
    exact = pn._parse_line
    monkeypatch.setattr(pn, "_parse_line", lambda ln: slow.append(ln) or exact(ln))
    rng = np.random.default_rng(7)
    body = []
    for tid in range(1, 40):
        n = int(rng.integers(1, 40))
        vals = _tricky_values(rng, 6 * n)
        for k in range(n):  # strictly increasing times, some with odd spellings
            vals[6 * k + 5] = [f"{10 * k}", f"{10 * k + 0.04:.2f}", f"{10 * k + 1:.1e}",
                               repr(10 * k + 0.1 + 0.2)][k % 4] if k else "-0.00"
        sep = "; " if tid % 5 else ";"
        body.append(sep.join([str(tid), "Car", "1.5", "-2"] + vals) + (sep if tid % 3 else ""))
    for eol in ("\n", "\r\n"):
        f = tmp_path / f"fast{len(eol)}.csv"
        f.write_bytes((HEAD.rstrip("\n") + eol + eol.join(body) + eol).encode())
        slow.clear()
        tr = _read_numbers(f)
        assert 0 < len(slow) < 39  # both paths used (lines with 1e3 or 17 digits: exact)
        assert len(tr) == 39 and tr.errors == []
        _assert_bits_equal(tr, _exact_frames(f))
        assert np.signbit(tr.time[0]) and tr.time[0] == 0.0  # "-0.00" stays -0.0
    slow.clear()
    f = write_pneuma_csv(tmp_path / "w.csv", _random_tracks(30, seed=2))
    tr = read_pneuma_csv(f)
    assert slow == [] and len(tr) == 30  # a canonical file never needs the exact parser
    _assert_bits_equal(tr, _exact_frames(f))
    # shortest-repr numbers (17 digits) are left to the exact parser, after a few batches
    slow.clear()
    tr40 = _random_tracks(40, seed=4)
    tr = read_pneuma_csv(write_pneuma_csv(tmp_path / "x.csv", tr40, decimals=None))
    assert tr.equals(tr40) and len(slow) == 40


def test_decode_fields_matches_float():
    from lasil_pyg.data.pneuma import _decode_fields

    rng = np.random.default_rng(3)
    texts = _tricky_values(rng, 20000) + [
        "5.", ".5", "1.2.3", "-", " 3", "  -3.25", "3 ", "3 4", "--1", "-.5", "nan", "inf", "",
        "+1", "1_0", "1-2", "- 1", "9007199254740993", "12345678901234567", "0x10", "1,5"]
    buf = ";".join(["0" * 16, *texts]).encode()
    vals, bad, sep = _decode_fields(buf)
    vals, bad = vals[1:], bad[1:]
    assert len(vals) == len(texts) and len(sep) == len(texts)
    for t, v, b in zip(texts, vals, bad):
        if not b:
            assert np.float64(float(t)).view(np.int64) == np.float64(v).view(np.int64), t
    taken = {t for t, b in zip(texts, bad) if not b}
    for t in ("-0.0000", "0", "007", "12", " 3", "  -3.25", "9007199254740992", "999999999999999"):
        assert t in taken
    for t in ("5.", ".5", "1.2.3", "-", "3 ", "3 4", "--1", "-.5", "nan", "inf", "", "+1", "1_0",
              "1-2", "- 1", "9007199254740993", "12345678901234567", "0x10", "1,5", "1e3",
              "0.30000000000000004"):
        assert t not in taken, t


def test_fast_path_errors_same_as_exact(tmp_path, monkeypatch):
    """Bad lines found by the vectorised decoder get the exact parser's messages."""
    import lasil_pyg.data.pneuma as pn

    monkeypatch.setattr(pn, "_BATCH_BYTES", 300)
    for case, (bad, needle) in sorted(BAD_LINES.items()):
        for eol in ("\n", "\r\n"):
            f = tmp_path / "e.csv"
            text = HEAD + _line(1, "Car", _frames(3)) + bad + _line(2, "Bus", _frames(2))
            f.write_bytes(text.replace("\n", eol).encode())
            with pytest.raises(ValueError, match=rf"e\.csv:3: .*{needle}"):
                read_pneuma_csv(f)
            tr = read_pneuma_csv(f, strict=False)
            assert list(tr.track_id) == [1, 2] and len(tr.errors) == 1, case
            assert tr.skipped == {case if case not in ("empty", "bad_id", "no_frames") else
                                  {"empty": "non_numeric", "bad_id": "non_numeric",
                                   "no_frames": "field_count"}[case]: 1}


def test_text_fallback_non_ascii_and_old_mac_lines(tmp_path):
    """Files the byte path does not take (non-ASCII, lone CR) read as before."""
    f = tmp_path / "u.csv"
    f.write_text("\ufeff" + HEAD + _line(1, "Car", _frames(2)) + _line(2, "Tramé", _frames(2)),
                 encoding="utf-8")
    with pytest.raises(ValueError, match=r"u\.csv:3: .*Tramé"):
        read_pneuma_csv(f)
    assert list(read_pneuma_csv(f, strict=False).track_id) == [1]
    g = tmp_path / "r.csv"  # lone '\r' line breaks (splitlines semantics)
    g.write_bytes((HEAD + _line(1, "Car", _frames(2)) + _line(2, "Bus", _frames(3)))
                  .replace("\n", "\r").encode())
    tr = read_pneuma_csv(g)
    assert list(tr.track_id) == [1, 2] and list(tr.lengths) == [2, 3]
    _assert_bits_equal(tr, _exact_frames(g))


# --------------------------------------------------- canonical (dot-anchored) decoder


def _canon_counts(monkeypatch):
    """Count the lines the canonical decoder takes and those it leaves to the other tiers."""
    import lasil_pyg.data.pneuma as pn

    _numpy_tiers(monkeypatch)
    seen = {"taken": 0, "left": 0}
    real = pn._canon_line

    def spy(*args):
        out = real(*args)
        seen["taken" if out is not None else "left"] += 1
        return out

    monkeypatch.setattr(pn, "_canon_line", spy)
    return seen


def test_canonical_writer_file_all_canonical(tmp_path, monkeypatch):
    import lasil_pyg.data.pneuma as pn

    seen = _canon_counts(monkeypatch)
    monkeypatch.setattr(pn, "_CHUNK_BYTES", 700)  # many line groups
    tr = _random_tracks(25, seed=8)
    tr.lon_acc[::7] = -0.0  # "-0.0000" must stay -0.0
    for eol in ("\n", "\r\n"):
        f = write_pneuma_csv(tmp_path / "c.csv", tr)
        f.write_bytes(f.read_bytes().replace(b"\n", eol.encode()))
        seen.update(taken=0, left=0)
        got = read_pneuma_csv(f)
        assert seen == {"taken": 25, "left": 0}
        _assert_bits_equal(got, _exact_frames(f))
        assert np.signbit(got.lon_acc[::7]).all()


@pytest.mark.parametrize("field", [
    "12", "1.2.3", "+1.5", "1.5x", "-.5", ".5", "12345.5", "1.1234567", "1e3", "- 1.5",
    "1-2.5", "1.5 ", " 1.5", "", "0x1.5", "1,5", "--1.5", "nan", "9.", "-0.0000", "007.50",
    "1.5;2.5"])
def test_canonical_odd_field_same_as_exact(tmp_path, monkeypatch, field):
    """One odd field inside an otherwise canonical line: same values or errors as before."""
    import lasil_pyg.data.pneuma as pn

    seen = _canon_counts(monkeypatch)
    frames = [f"{v:.4f}" for v in _frames(3)]
    frames[7] = field  # frame 2, lon
    line = "; ".join(["4", "Car", "1.00", "2.000000", *frames]) + "; \n"
    f = tmp_path / "o.csv"
    f.write_text(HEAD + _line(1, "Car", _frames(2)) + line + _line(2, "Bus", _frames(2)))
    try:
        expect = pn._parse_line(line.rstrip("\n"))[4]
    except pn._LineError:
        expect = None
    if expect is None:
        with pytest.raises(ValueError, match=r"o\.csv:3: "):
            _read_numbers(f)
        assert list(_read_numbers(f, strict=False).track_id) == [1, 2]
        assert seen["taken"] <= 2 * 2  # the odd line was never taken
        return
    tr = _read_numbers(f)
    _assert_bits_equal(tr, _exact_frames(f))
    canonical = field in ("-0.0000", "007.50", "9.")
    assert seen["left"] == (0 if canonical else 1)


def test_canonical_dots_close_together_and_long_lines(tmp_path, monkeypatch):
    """Short fields (dots 5 bytes apart), a line longer than a line group, mixed lines."""
    import lasil_pyg.data.pneuma as pn

    seen = _canon_counts(monkeypatch)
    monkeypatch.setattr(pn, "_CHUNK_BYTES", 64)
    frames = sum(([f"{k % 10}.{k % 7}", "1.2", "0.0", "-0.0", "5.0", f"{k}.{k % 10}"]
                  for k in range(1, 60)), [])
    short = "; ".join(["7", "Taxi", "0.5", "0.5", *frames])
    long_tr = _random_tracks(3, seed=1)
    f = write_pneuma_csv(tmp_path / "l.csv", long_tr)
    body = f.read_text().splitlines()
    text = "\n".join(body[:2] + [short + "; "] + body[2:] + [short.replace("7; Taxi", "8; Bus")
                                                             + ";"]) + "\n"
    f.write_text(text)
    tr = _read_numbers(f)
    assert list(tr.track_id) == [3, 7, 6, 9, 8]
    _assert_bits_equal(tr, _exact_frames(f))
    assert seen == {"taken": 5, "left": 0}


def test_canonical_line_without_dot_field_not_dropped(tmp_path):
    """A frame of integers (no dots) inside a canonical line is read, not skipped."""
    frames = [f"{v:.4f}" for v in _frames(3)]
    frames[6:12] = ["37", "23", "4", "0", "0", "1"]  # frame 2 without dots; time 1 > 0.04
    frames[17] = "2.00"
    line = "; ".join(["4", "Car", "1.00", "2.000000", *frames]) + "; \n"
    f = tmp_path / "d.csv"
    f.write_text(HEAD + line)
    tr = read_pneuma_csv(f)
    assert tr.n_points == 3 and tr.lat[1] == 37.0 and tr.time.tolist() == [0.0, 1.0, 2.0]


def test_mapped_file_end_and_reread(tmp_path, monkeypatch):
    """Files read through a memory map: last line without '\\n' near the end of the map,
    the map released (the file can be rewritten and read again), same bits as exact."""

    import lasil_pyg.data.pneuma as pn

    seen = _canon_counts(monkeypatch)
    closed = []
    real_close = pn._close
    monkeypatch.setattr(pn, "_close", lambda d: real_close(d) or closed.append(d.closed))
    f = write_pneuma_csv(tmp_path / "m.csv", _random_tracks(12, seed=6))
    raw = f.read_bytes()
    assert len(raw) > 8192  # memory-mapped, several line groups
    for cut in (0, 1, 3):  # drop '\n', then also '; ' and '\n' of the last line
        f.write_bytes(raw[:len(raw) - cut] if cut != 3 else raw[:-3] + b";")
        seen.update(taken=0, left=0)
        tr = read_pneuma_csv(f)
        assert len(tr) == 12 and seen == {"taken": 12, "left": 0}
        _assert_bits_equal(tr, _exact_frames(f))
    f.write_bytes(raw[:-3] + b"\n")  # last line without trailing separator: second tier
    tr = read_pneuma_csv(f)
    assert len(tr) == 12 and seen["left"] == 1
    _assert_bits_equal(tr, _exact_frames(f))
    assert closed == [True] * 4  # every map released as soon as the file was read


def test_group_dots_near_end_same_as_padded():
    """The padded copy used at the end of an unpadded (mapped) text finds the same dots."""
    import lasil_pyg.data.pneuma as pn

    text = b"x" * 40 + b"; 12.5; -3.25; 7.125; 0.5;" * 20 + b"; 1.5"
    padded = np.zeros(8 + len(text) + 40 + (-len(text)) % 8, np.uint8)
    padded[8:8 + len(text)] = np.frombuffer(text, np.uint8)
    ref = pn._canon_batch(padded, padded.view(np.uint64), 2, -(-(8 + len(text)) // 4))
    bare = np.frombuffer(text, np.uint8)
    words = np.frombuffer(text, np.uint64, count=len(text) // 8)
    got = pn._group_dots(bare, words, 0, len(text))
    assert np.array_equal(got[0], ref[0] - 8)
    assert np.array_equal(got[1].view(np.int64), ref[1].view(np.int64))
    assert np.array_equal(got[2], ref[2]) and got[2].sum() == 80  # last field: no ';' after


# ------------------------------------------------------------ value ranges, gaps, decoding

PERIOD_NAME = "20181024_d1_0830_0900.csv"  # 1800 s (+ PERIOD_SLACK_S)


def _set(frames, frame, col, value):
    out = list(frames)
    out[6 * frame + col] = value
    return out


RANGE_LINES = {  # reason: (bad line 3 of a file named PERIOD_NAME, field named)
    "lat_range": (_line(9, "Car", _set(_frames(3), 1, 0, 95.5)), r"field 11 \(lat \(frame 2\)\)"),
    "lon_range": (_line(9, "Car", _set(_frames(3), 2, 1, -180.25)),
                  r"field 18 \(lon \(frame 3\)\): longitude"),
    "speed_range": (_line(9, "Car", _set(_frames(3), 0, 2, 250.0)),
                    r"field 7 \(speed \(frame 1\)\): speed 250.0 km/h outside 0..200"),
    "speed_range ": (_line(9, "Car", _set(_frames(3), 2, 2, -0.5)), r"field 19 \(speed"),
    "time_range": (_line(9, "Car", _frames(3, t0=-0.08)),
                   r"field 10 \(time \(frame 1\)\): negative time -0.08"),
    "time_range ": (_line(9, "Car", _frames(3, t0=1802.0)),
                    r"field 16 \(time \(frame 2\)\): time 1802.04 s after 1802 s .*1800 s period"),
    "avg_speed_range": ("9; Car; 12.5; 300.5; " + "; ".join(map(str, _frames(2))) + "\n",
                        r"field 4 \(avg_speed\)"),
    "traveled_d_range": ("9; Car; -1.5; 30.1; " + "; ".join(map(str, _frames(2))) + "\n",
                         r"field 3 \(traveled_d\): negative distance"),
    "track_id_range": (_line(2**63, "Car", _frames(2)), r"field 1 \(track_id\): track id 9223"),
    "track_id_range ": (_line(-3, "Car", _frames(2)), r"field 1 \(track_id\): track id -3"),
}


@pytest.mark.parametrize("case", sorted(RANGE_LINES))
@pytest.mark.parametrize("sep", ["; ", ";"])  # canonical decoder / the other tiers
def test_range_errors_named_strict_and_counted(tmp_path, case, sep):
    bad, needle = RANGE_LINES[case]
    f = tmp_path / PERIOD_NAME
    text = HEAD + _line(1, "Car", _frames(3)) + bad + _line(2, "Bus", _frames(2, t0=1799.0))
    f.write_text(text.replace("; ", sep))
    with pytest.raises(ValueError, match=rf"{PERIOD_NAME}:3: {needle}"):
        read_pneuma_csv(f)
    tr = read_pneuma_csv(f, strict=False)
    assert list(tr.track_id) == [1, 2]
    assert tr.skipped == {case.strip(): 1} and len(tr.errors) == 1
    assert tr.errors[0].startswith(f"{f}:3: field ")


def test_time_bound_from_file_name(tmp_path):
    ok = HEAD + _line(1, "Car", _frames(2, t0=1801.9))
    late = HEAD + _line(1, "Car", _frames(2, t0=1802.0))
    (tmp_path / PERIOD_NAME).write_text(ok)
    assert read_pneuma_csv(tmp_path / PERIOD_NAME).time.max() == 1801.94
    (tmp_path / PERIOD_NAME).write_text(late)
    with pytest.raises(ValueError, match="after 1802 s"):
        read_pneuma_csv(tmp_path / PERIOD_NAME)
    short = tmp_path / "20181024_d1_0830_0845.csv"  # 900 s
    short.write_text(HEAD + _line(1, "Car", _frames(2, t0=950.0)))
    with pytest.raises(ValueError, match="after 902 s .*900 s period"):
        read_pneuma_csv(short)
    other = tmp_path / "any_name.csv"  # no period: only the one-day bound
    other.write_text(late)
    assert len(read_pneuma_csv(other)) == 1
    other.write_text(HEAD + _line(1, "Car", ["37.9", "23.7", "1.0", "0", "0", "1e300"]))
    with pytest.raises(ValueError, match=r"any_name\.csv:2: .*time 1e\+300 s after 86400"):
        read_pneuma_csv(other)


def test_range_checks_off(tmp_path):
    f = tmp_path / PERIOD_NAME
    f.write_text(HEAD + RANGE_LINES["speed_range"][0] + RANGE_LINES["time_range "][0]
                 .replace("9;", "8;", 1))
    tr = read_pneuma_csv(f, check_ranges=False)
    assert len(tr) == 2 and tr.speed.max() == 250.0
    with pytest.raises(ValueError, match="track id"):  # ids must fit int64 anyway
        (tmp_path / "i.csv").write_text(HEAD + RANGE_LINES["track_id_range"][0])
        read_pneuma_csv(tmp_path / "i.csv", check_ranges=False)


def test_strict_raises_first_bad_line_in_file_order(tmp_path):
    f = tmp_path / PERIOD_NAME
    rng_bad, syn_bad = RANGE_LINES["lat_range"][0], BAD_LINES["non_numeric"][0]
    f.write_text(HEAD + _line(1, "Car", _frames(2)) + rng_bad + syn_bad.replace("9;", "8;"))
    with pytest.raises(ValueError, match=":3: .*lat"):
        read_pneuma_csv(f)
    f.write_text(HEAD + _line(1, "Car", _frames(2)) + syn_bad + rng_bad.replace("9;", "8;"))
    with pytest.raises(ValueError, match=":3: .*speed"):
        read_pneuma_csv(f)
    tr = read_pneuma_csv(f, strict=False)
    assert tr.skipped == {"non_numeric": 1, "lat_range": 1} and list(tr.track_id) == [1]


def test_range_error_in_large_canonical_file_same_as_exact(tmp_path, monkeypatch):
    """The vectorised column check flags the same line and message as the exact parser."""
    import lasil_pyg.data.pneuma as pn

    monkeypatch.setattr(pn, "_CHUNK_BYTES", 900)  # many line groups
    tr = _random_tracks(40, seed=11)
    tr.speed[int(tr.offsets[17]) + 2] = 201.0
    tr.lat[int(tr.offsets[30])] = -91.0
    f = write_pneuma_csv(tmp_path / PERIOD_NAME, tr)
    g = tmp_path / "exact" / PERIOD_NAME
    g.parent.mkdir()
    g.write_text(f.read_text().replace("; ", ";"))  # no canonical line
    for path in (f, g):
        with pytest.raises(ValueError, match=r":19: field \d+ \(speed \(frame 3\)\): speed 201"):
            read_pneuma_csv(path)
        got = read_pneuma_csv(path, strict=False)
        assert got.skipped == {"speed_range": 1, "lat_range": 1}
        assert [e.split(": ", 1)[1] for e in got.errors] == [
            "field 19 (speed (frame 3)): speed 201.0 km/h outside 0..200 km/h",
            "field 5 (lat (frame 1)): latitude -91.0 outside -90..90 degrees"]
        assert got.equals(PneumaTracks(**_rounded(tr, 17, 30)))


def _rounded(tr, *drop):
    """What the reader gives for ``tr`` written with the default decimals, minus ``drop``."""
    keep = np.isin(np.arange(len(tr)), drop, invert=True)
    sub = tr.select(keep)
    d = {"lat": 6, "lon": 6, "speed": 4, "lon_acc": 4, "lat_acc": 4, "time": 2}
    out = {n: getattr(sub, n) for n in ("track_id", "vtype", "offsets")}
    out["traveled_d"] = np.array([float(f"{v:.2f}") for v in sub.traveled_d])
    out["avg_speed"] = np.array([float(f"{v:.6f}") for v in sub.avg_speed])
    for n, k in d.items():
        out[n] = np.array([float(f"{v:.{k}f}") for v in getattr(sub, n)])
    return out


def test_time_gap_splits_track(tmp_path):
    f = tmp_path / PERIOD_NAME
    gap = _frames(3, t0=10.0) + _frames(2, t0=11.2) + _frames(4, t0=20.0)  # 1.12 s, 8.8 s
    f.write_text(HEAD + _line(5, "Car", _frames(3)) + _line(7, "Taxi", gap)
                 + _line(3, "Bus", _frames(26, t0=30.0)))  # steps of exactly 1 s are no gap
    tr = read_pneuma_csv(f)
    assert list(tr.track_id) == [5, 7, 8, 9, 3] and list(tr.raw_id) == [5, 7, 7, 7, 3]
    assert list(tr.lengths) == [3, 3, 2, 4, 26] and tr.gap_splits == 2
    assert list(tr.vtype) == [0, 1, 1, 1, 3] and tr.skipped == {}
    assert tr.time[6:8].tolist() == [11.2, 11.24]
    # no grid point is interpolated inside a gap
    _, steps, _ = resample_tracks(tr.offsets, tr.time, tr.lat, dt=0.4)
    t = steps * 0.4
    assert not ((t > 10.09) & (t < 11.19)).any() and not ((t > 11.25) & (t < 19.99)).any()
    # one line per piece when written: reading it back splits nothing and changes nothing
    (tmp_path / "w").mkdir()
    g = write_pneuma_csv(tmp_path / "w" / PERIOD_NAME, tr)
    back = read_pneuma_csv(g)
    assert back.equals(tr) and back.gap_splits == 0 and list(back.raw_id) == list(back.track_id)
    one = read_pneuma_csv(f, max_gap=None)
    assert list(one.track_id) == [5, 7, 3] and one.gap_splits == 0
    assert read_pneuma_csv(f, max_gap=10.0).gap_splits == 0
    sub = tr.select([1, 2])
    assert list(sub.raw_id) == [7, 7] and list(sub.track_id) == [7, 8]


def test_resampling_refuses_huge_grids():
    with pytest.raises(ValueError, match="grid points"):
        resample_tracks(np.array([0, 2]), np.array([0.0, 1e9]), np.zeros(2))
    with pytest.raises(ValueError, match="grid points"):
        resample_track(np.array([0.0, 1e9]), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        resample_tracks(np.array([0, 1]), np.array([1e300]), np.zeros(1))
    with pytest.raises(ValueError, match="finite"):
        resample_tracks(np.array([0, 2]), np.array([0.0, np.nan]), np.zeros(2))


def test_decode_errors_name_file_and_line(tmp_path):
    f = tmp_path / PERIOD_NAME
    body = (HEAD + _line(1, "Car", _frames(2))).encode() + b"2; Car\xff\xfe; 1; 2; " \
        + "; ".join(map(str, _frames(1))).encode() + b"\n" + _line(3, "Bus", _frames(2)).encode()
    f.write_bytes(body)
    with pytest.raises(ValueError, match=rf"{PERIOD_NAME}:3: not UTF-8 text: byte 0xff at "
                                         "character 7"):
        read_pneuma_csv(f)
    tr = read_pneuma_csv(f, strict=False)
    assert list(tr.track_id) == [1, 3] and tr.skipped == {"not_utf8": 1}
    assert tr.errors[0].startswith(f"{f}:3: not UTF-8")
    # line numbers as str.splitlines counts them, also after form feeds and '\r' breaks
    f.write_bytes(HEAD.encode() + b"\x0c\r" + _line(1, "Car", _frames(2)).encode() + b"\x80\n")
    assert (HEAD + "\x0c\r" + _line(1, "Car", _frames(2)) + "X\n").splitlines()[4] == "X"
    with pytest.raises(ValueError, match=rf"{PERIOD_NAME}:5: not UTF-8"):
        read_pneuma_csv(f)
    # a binary file: its first line is no header, named as such in both modes
    g = tmp_path / "blob.csv"
    g.write_bytes(bytes(range(256)) * 40)
    for strict in (True, False):
        with pytest.raises(ValueError, match=r"blob\.csv:1: "):
            read_pneuma_csv(g, strict=strict)


# bounds as the README states them (lat, lon, speed km/h; time of a 1800 s period + 2 s)
_BAD_VALUES = {0: [-90.5, 90.000001, 123.5], 1: [-180.5, 180.25, 999.0],
               2: [-0.0001, 200.0001, 5000.0]}
_RANGE_REASON = {0: "lat_range", 1: "lon_range", 2: "speed_range", 5: "time_range"}


@st.composite
def _raw_files(draw):
    """Tracks in hundredths of a second (exact), some values out of range, some time gaps."""
    n = draw(st.integers(1, 7))
    lines = []
    for i in range(n):
        k = draw(st.integers(1, 10))
        start = draw(st.sampled_from([0, 4, 100, 179800, 179900, -8]))
        steps = draw(st.lists(st.sampled_from([4, 4, 4, 100, 101, 250]), min_size=k - 1,
                              max_size=k - 1))
        h = np.concatenate([[start], start + np.cumsum(steps, dtype=np.int64)]).astype(int)
        rows = [[37.98 + 0.000001 * j, 23.73, 10.5, 0.1, -0.2, hj / 100]
                for j, hj in enumerate(h.tolist())]
        for _ in range(draw(st.integers(0, 2)) if draw(st.booleans()) else 0):
            f, c = draw(st.integers(0, k - 1)), draw(st.sampled_from([0, 1, 2]))
            rows[f][c] = draw(st.sampled_from(_BAD_VALUES[c]))
        lines.append((10 + 3 * i, rows, h))
    return lines


def _expected(lines, period_hi=180200):
    """Reference model: (reason or None per line, pieces [(raw id, [row indices])])."""
    reasons, pieces = [], []
    for tid, rows, h in lines:
        reason = None
        for j, r in enumerate(rows):
            for c in range(6):
                if c == 5:
                    bad = not 0 <= h[j] <= period_hi
                elif c in _BAD_VALUES:
                    bad = not {0: -90 <= r[0] <= 90, 1: -180 <= r[1] <= 180,
                               2: 0 <= r[2] <= 200}[c]
                else:
                    bad = False
                if bad and reason is None:
                    reason = _RANGE_REASON[c]
        reasons.append(reason)
        if reason is None:
            cuts = [0] + [j for j in range(1, len(h)) if h[j] - h[j - 1] > 100] + [len(h)]
            pieces += [(tid, list(range(a, b))) for a, b in zip(cuts[:-1], cuts[1:])]
    return reasons, pieces


@settings(max_examples=60, deadline=None)
@given(lines=_raw_files(), canonical=st.booleans())
def test_ranges_and_gaps_property(tmp_path_factory, lines, canonical):
    d = tmp_path_factory.mktemp("prop")
    f = d / PERIOD_NAME
    sep = "; " if canonical else ";"
    body = "".join(sep.join([str(tid), "Car", "1.5", "20.0"]
                            + [f"{v:.6f}" if c < 3 else f"{v:.2f}" if c == 5 else f"{v:.4f}"
                               for r in rows for c, v in enumerate(r)]) + sep + "\n"
                   for tid, rows, _ in lines)
    f.write_text(HEAD + body)
    reasons, pieces = _expected(lines)
    first_bad = next((i for i, r in enumerate(reasons) if r), None)
    if first_bad is not None:
        with pytest.raises(ValueError, match=rf"{PERIOD_NAME}:{first_bad + 2}: field \d+ \("):
            read_pneuma_csv(f)
    tr = read_pneuma_csv(f, strict=False)
    counts: dict = {}
    for r in reasons:
        if r:
            counts[r] = counts.get(r, 0) + 1
    assert tr.skipped == counts and len(tr.errors) == sum(counts.values())
    assert list(tr.raw_id) == [tid for tid, _ in pieces]
    assert len(set(tr.track_id.tolist())) == len(tr)  # split pieces get distinct ids
    assert tr.gap_splits == len(pieces) - len({tid for tid, _ in pieces})
    rows_of = {tid: (rows, h) for tid, rows, h in lines}
    for i, (tid, idx) in enumerate(pieces):
        rows, h = rows_of[tid]
        got = tr.track(i)
        assert got["time"].tolist() == [h[j] / 100 for j in idx]
        assert got["speed"].tolist() == [float(f"{rows[j][2]:.6f}") for j in idx]
        if len(idx) > 1:
            assert np.diff(got["time"]).max() <= 1.0 + 1e-9
    # resampling the pieces never spans a gap: grid counts bounded by the points
    g_off, _, _ = resample_tracks(tr.offsets, tr.time, tr.lat, dt=0.4)
    assert (np.diff(g_off) <= tr.lengths * 3 + 1).all()


@settings(max_examples=40, deadline=None)
@given(blob=st.binary(max_size=400), where=st.integers(0, 3))
def test_garbage_bytes_only_value_errors(tmp_path_factory, blob, where):
    """Arbitrary bytes anywhere: a named ValueError or a clean read, never anything else."""
    d = tmp_path_factory.mktemp("junk")
    f = d / PERIOD_NAME
    good = (HEAD + _line(1, "Car", _frames(3)) + _line(2, "Bus", _frames(2))).encode()
    cut = [0, len(HEAD), len(HEAD) + 20, len(good)][where]
    f.write_bytes(good[:cut] + blob + good[cut:])
    for strict in (True, False):
        try:
            tr = read_pneuma_csv(f, strict=strict)
        except ValueError as err:
            assert str(err).startswith(f"{f}:"), err
        else:
            assert len(tr.errors) == sum(v for k, v in tr.skipped.items()
                                         if k not in ("pedestrian", "bicycle"))


# ------------------------------------------------------- per-line checks while decoding


def _mixed_file(tmp_path, name=PERIOD_NAME):
    """Many canonical lines with, in between: a range error, a time gap, times going back
    inside a canonical line, a non-numeric field and a line of the second tier."""
    tr = _random_tracks(40, seed=21)
    f = write_pneuma_csv(tmp_path / name, tr)
    lines = f.read_text().splitlines(keepends=True)
    lines[6] = lines[6].replace("; 37.9", "; 97.9", 1)  # lat out of range (canonical line)
    gap = _frames(3, t0=10.0) + _frames(2, t0=11.5)  # a 1.42 s step: split there
    back = _frames(2, t0=5.0) + _frames(2, t0=4.0)  # times not increasing
    lines[12:12] = [_line(500, "Car", gap), _line(501, "Bus", back),
                    _line(502, "Taxi", _frames(3)).replace("4.9178", "4.9x78", 1),
                    _line(503, "Car", _frames(4), sep=";")]  # no blanks: second tier
    f.write_text("".join(lines))
    return f


@pytest.mark.parametrize("strict", [False, True])
def test_line_checks_in_groups_same_as_exact(tmp_path, monkeypatch, strict):
    """Canonical lines checked as they are stored (times, ranges, gaps), over many line
    groups: the same tracks, errors and splits as the exact parser (a copy of the file
    without canonical lines)."""
    import lasil_pyg.data.pneuma as pn

    seen = _canon_counts(monkeypatch)
    monkeypatch.setattr(pn, "_CHUNK_BYTES", 700)  # dozens of groups
    f = _mixed_file(tmp_path)
    g = tmp_path / "exact" / PERIOD_NAME
    g.parent.mkdir()
    g.write_text(f.read_text().replace("; ", ";"))
    got = {}
    for key, path in (("canonical", f), ("exact", g)):
        if strict:
            with pytest.raises(ValueError) as err:
                read_pneuma_csv(path)
            got[key] = str(err.value).split(":", 1)[1]  # the folder differs
        else:
            got[key] = read_pneuma_csv(path, strict=False)
    if strict:
        assert got["canonical"] == got["exact"]
        assert got["canonical"].startswith("7: field 5 (lat (frame 1)): latitude 97.9")
        return
    one, exact = got["canonical"], got["exact"]
    assert seen["taken"] >= 40  # the canonical lines (and the range error) were taken
    assert exact.equals(one) and exact.skipped == one.skipped and one.gap_splits == 1
    assert list(exact.raw_id) == list(one.raw_id)
    assert [e.split(":", 1)[1] for e in exact.errors] == [
        e.split(":", 1)[1] for e in one.errors]
    assert one.skipped == {"lat_range": 1, "time_not_increasing": 1, "non_numeric": 1}
    assert 500 in one.track_id and 503 in one.track_id and 501 not in one.track_id
    _assert_bits_equal(read_pneuma_csv(f, strict=False, max_gap=None), _kept_frames(g))


def _kept_frames(path):
    """Frames of the lines the exact parser keeps (valid, in range), in file order."""
    from lasil_pyg.data.pneuma import _Limits, _LineError, _parse_line

    lim = _Limits(path)
    with open(path, encoding="utf-8", newline="") as fh:
        lines = fh.read().splitlines()[1:]
    out = []
    for ln in lines:
        try:
            fr = _parse_line(ln)[4]
        except _LineError:
            continue
        if lim.line_error(fr) is None:
            out.append(fr)
    return out


def test_gap_check_per_line_same_as_split(tmp_path, monkeypatch):
    """Splits are found per line while decoding; the result is split_time_gaps' on the
    unsplit tracks, and a file without gaps is not split at all."""
    import lasil_pyg.data.pneuma as pn
    from lasil_pyg.data.pneuma import split_time_gaps

    monkeypatch.setattr(pn, "_CHUNK_BYTES", 700)
    f = _mixed_file(tmp_path)
    for max_gap in (1.0, 0.03, 0.04, 5.0):
        tr = read_pneuma_csv(f, strict=False, max_gap=max_gap)
        ref = split_time_gaps(read_pneuma_csv(f, strict=False, max_gap=None), max_gap)
        assert tr.equals(ref) and tr.gap_splits == ref.gap_splits
        assert list(tr.raw_id) == list(ref.raw_id)
    calls = []
    monkeypatch.setattr(pn, "split_time_gaps", lambda t, g: calls.append(g) or t)
    plain = write_pneuma_csv(tmp_path / "p.csv", _random_tracks(20, seed=2))
    read_pneuma_csv(plain)
    assert calls == []  # no step above 1 s: no pass over the whole time column
