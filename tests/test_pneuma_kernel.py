"""The compiled first tier of the raw pNEUMA reader (``lasil_pyg/data/_pneuma_kernel.c``).

Its numbers must be bit-identical to ``float()``, its lines to the exact per-line parser,
and a file must read the same (tracks, errors, skips, splits) with it and with the numpy
decoders it replaces. Tests that need the compiled module skip when it is not built; the
fallback tests run either way.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_pneuma import (
    BAD_LINES,
    HEAD,
    PERIOD_NAME,
    RANGE_LINES,
    _assert_bits_equal,
    _exact_frames,
    _frames,
    _line,
    _mixed_file,
    _random_tracks,
    _tricky_values,
)

import lasil_pyg.data.pneuma as pn
from lasil_pyg.data.pneuma import read_pneuma_csv, write_pneuma_csv

K = pn._KERNEL
NOT_BUILT = ("lasil_pyg.data._pneuma_kernel is not built (no C compiler when the package was "
             "installed; `python setup.py build_ext --inplace` builds it)")
needs_kernel = pytest.mark.skipif(K is None, reason=NOT_BUILT)


def _bits(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).view(np.int64)


def _float_or_none(text: str):
    try:
        return float(text)
    except ValueError:
        return None


def _both(path, **kw):
    """The file read with the kernel and with the numpy decoders: (kernel, numpy), each a
    PneumaTracks or the message of the ValueError it raised."""
    if K is None:
        pytest.skip(NOT_BUILT)
    out = []
    for kernel in (True, False):
        try:
            out.append(read_pneuma_csv(path, kernel=kernel, **kw))
        except ValueError as err:
            out.append(str(err))
    return out


def _assert_same(a, b):
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    assert a.equals(b) and _bits(a.time).tolist() == _bits(b.time).tolist()
    for name in ("lat", "lon", "speed", "lon_acc", "lat_acc", "traveled_d", "avg_speed"):
        assert np.array_equal(_bits(getattr(a, name)), _bits(getattr(b, name))), name
    assert a.skipped == b.skipped and a.errors == b.errors
    assert list(a.raw_id) == list(b.raw_id) and a.gap_splits == b.gap_splits


# ------------------------------------------------------------------ choosing the decoder


def test_fallback_when_not_built_or_turned_off(tmp_path, monkeypatch):
    f = write_pneuma_csv(tmp_path / "a.csv", _random_tracks(5, seed=1))
    ref = read_pneuma_csv(f, kernel=False)
    _assert_bits_equal(ref, _exact_frames(f))
    monkeypatch.setenv(pn.PURE_READER_ENV, "1")
    assert pn.reader_kernel() is None and pn.reader_kernel(False) is None
    monkeypatch.setenv(pn.PURE_READER_ENV, "0")
    assert pn.reader_kernel() is K
    monkeypatch.delenv(pn.PURE_READER_ENV)
    assert pn.reader_kernel() is K
    monkeypatch.setattr(pn, "_KERNEL", None)  # as if it had not been built
    assert pn.reader_kernel() is None
    with pytest.raises(ImportError, match="not built"):
        read_pneuma_csv(f, kernel=True)
    _assert_same(read_pneuma_csv(f), ref)


@needs_kernel
def test_default_uses_kernel_env_turns_it_off(tmp_path, monkeypatch):
    monkeypatch.delenv(pn.PURE_READER_ENV, raising=False)
    calls = []
    real = pn._FrameStore.put_text
    monkeypatch.setattr(pn._FrameStore, "put_text",
                        lambda self, *a: calls.append(1) or real(self, *a))
    f = write_pneuma_csv(tmp_path / "a.csv", _random_tracks(4, seed=2))
    read_pneuma_csv(f)
    assert len(calls) == 4
    monkeypatch.setenv(pn.PURE_READER_ENV, "1")
    read_pneuma_csv(f)
    read_pneuma_csv(f, kernel=False)
    assert len(calls) == 4
    read_pneuma_csv(f, kernel=True)  # the argument wins over the environment
    assert len(calls) == 8


# ------------------------------------------------------------------ numbers == float()

_EDGE = [
    "0", "-0", "+0", "0.0", "-0.0000", "007", "5.", ".5", "-.5", "+.5", "1e5", "1E-5",
    "1e+05", "-5.e3", ".5e1", "0.30000000000000004", "9007199254740992", "9007199254740993",
    "9007199254740995", "4.9e-324", "2.4703282292062327e-324", "2.2250738585072011e-308",
    "1.7976931348623157e308", "1.7976931348623158e308", "1.8e308", "1e-400", "0e999999",
    "123456789.123456789", "1234567.1234567", "12345678.5", "99999999.99999999",
    "0.000000000000000000000000000001", "1" * 40, "1e22", "1e23", "9e22", "8.5e-23",
    "37.977391", "-23.737688", " 3 ", "\t-3.25\t",
    # not numbers for the kernel (float() may still take some: the exact parser names them)
    "", " ", "-", "+", ".", "-.", "1e", "1e+", "e5", "1.2.3", "--1", "+-1", "- 1", "1 2",
    "1_0", "0x10", "nan", "inf", "-inf", "Infinity", "1e400", "1,5", "\x0b1", "1\x0c",
    "١",
]


def _number_texts():
    sign = st.sampled_from(["", "-", "+"])
    digits = st.text("0123456789", max_size=22)
    exp = st.one_of(st.just(""), st.builds(lambda e, s, d: e + s + d, st.sampled_from("eE"),
                                           st.sampled_from(["", "-", "+"]),
                                           st.text("0123456789", min_size=1, max_size=4)))
    blank = st.text(" \t", max_size=2)
    plain = st.builds(lambda b1, s, i, dot, f, e, b2: b1 + s + i + dot + f + e + b2,
                      blank, sign, digits, st.sampled_from(["", "."]), digits, exp, blank)
    floats = st.floats(allow_nan=False, allow_infinity=False)
    return st.one_of(plain, st.sampled_from(_EDGE), floats.map(repr),
                     st.builds(lambda x, k: f"{x:.{k}f}", floats.filter(lambda x: abs(x) < 1e30),
                               st.integers(0, 20)),
                     st.builds(lambda x, k: f"{x:.{k}e}", floats, st.integers(0, 20)))


@needs_kernel
@settings(max_examples=1500, deadline=None)
@given(text=_number_texts())
def test_kernel_number_is_float_bit_for_bit(text):
    got = K.decode_fields(text.encode())
    want = _float_or_none(text)
    if got is None:  # declined: float() may take it (nan, 1_0, ...) but never ours alone
        return
    assert want is not None and np.isfinite(want), text
    assert len(got) == 1 and _bits(got[0]) == _bits(want), text


@needs_kernel
def test_kernel_numbers_edge_cases():
    taken = {}
    for text in _EDGE:
        got = K.decode_fields(text.encode())
        if got is not None:
            taken[text] = got[0]
            assert _bits(got[0]) == _bits(float(text)), text
    for text in ("0", "-0", "5.", ".5", "+.5", "1e5", "-5.e3", "9007199254740993", "4.9e-324",
                 "1.7976931348623157e308", "1e-400", "1" * 40, " 3 ", "\t-3.25\t"):
        assert text in taken, text
    for text in ("", " ", "-", ".", "1e", "e5", "1.2.3", "- 1", "1 2", "1_0", "0x10", "nan",
                 "inf", "1e400", "1.8e308", "1,5", "\x0b1", "1\x0c", "١"):
        assert text not in taken, text
    assert np.signbit(taken["-0.0000"]) and np.signbit(taken["-0"])
    # many random decimals in one buffer, like a line's fields
    rng = np.random.default_rng(5)
    texts = [t for t in _tricky_values(rng, 30000)]
    got = K.decode_fields(";".join(texts).encode())
    assert got is not None and _bits(got).tolist() == _bits([float(t) for t in texts]).tolist()
    # separators and blanks: the trimming of _parse_tail
    assert K.decode_fields(b" 1 ;\t2\t; 3; \t") == [1.0, 2.0, 3.0]
    for bad in (b"1;;2", b";1", b"1;2;;", b"1; ;", b"", b" ; "):
        assert K.decode_fields(bad) is None, bad


@needs_kernel
def test_kernel_reads_only_its_range():
    """Digits right after the end are not part of the last field; the end of the buffer
    (no padding after it, as in a memory map) is read safely."""
    out = np.zeros((6, 4))
    data = b"xx1.5;2;3;4;5;6.25" + b"987654321"
    assert K.decode_frames(data, 2, 18, out, 0, None, np.inf) == (1, False, False)
    assert out[:, 0].tolist() == [1.5, 2, 3, 4, 5, 6.25]
    for cut in range(2, 19):  # the text ending at every byte of an unpadded buffer
        got = K.decode_frames(data[:cut], 2, cut, out, 1, None, np.inf)
        assert got == ((1, False, False) if cut >= 15 else None), cut  # 6 fields from 15 on
        if got:
            assert out[5, 1] == float(data[14:cut])
    assert K.decode_frames(data, 2, 18, out, 4, None, np.inf) is None  # no room left
    with pytest.raises(ValueError):
        K.decode_frames(data, 2, 99, out, 0, None, np.inf)
    with pytest.raises(ValueError):
        K.decode_frames(data, 2, 18, np.zeros((5, 4)), 0, None, np.inf)


@needs_kernel
def test_kernel_frame_checks():
    """Times strictly increasing (else declined), range and gap flags, non-finite declined."""
    out = np.zeros((6, 8))
    lo = np.array([-90, -180, 0, -np.inf, -np.inf, 0.0])
    hi = np.array([90, 180, 200, np.inf, np.inf, 1802.0])
    b = np.concatenate([lo, hi])

    def run(frames, gap=np.inf):
        text = "; ".join(map(str, frames)).encode()
        return K.decode_frames(text, 0, len(text), out, 0, b, gap)

    good = _frames(3)
    assert run(good) == (3, False, False)
    assert out[5, :3].tolist() == [0.0, 0.04, 0.08]
    assert run(good, gap=0.03) == (3, False, True)
    assert run(good, gap=0.04) == (3, False, False)  # 0.04 - 0.0 == 0.04: no gap
    assert run(good[:-1] + [0.04]) is None  # equal times
    assert run(good[:-1] + [0.02]) is None
    assert run([95.5] + good[1:]) == (3, True, False)
    assert run(good[:9] + [-1e300] + good[10:]) == (3, False, False)  # accelerations: any
    assert run(good[:-1] + [1803.0]) == (3, True, False)
    assert run(good[:-1] + ["1e309"]) is None
    assert run(good[:-2]) is None  # a group cut short


# ------------------------------------------------------- files: kernel == numpy decoders


def test_kernel_and_numpy_same_on_writer_files(tmp_path):
    tr = _random_tracks(30, seed=9)
    tr.lon_acc[::5] = -0.0
    for decimals in (pn.DEFAULT_DECIMALS, None):
        f = write_pneuma_csv(tmp_path / "w.csv", tr, decimals=decimals)
        k, n = _both(f)
        _assert_same(k, n)
        _assert_bits_equal(k, _exact_frames(f))


@needs_kernel
def test_kernel_takes_odd_but_valid_lines(tmp_path, monkeypatch):
    """Exponents, 17-digit reprs, '+', tabs, odd spacing: the kernel takes every such line
    (the exact parser is never called) and gives its bits."""
    rng = np.random.default_rng(7)
    body = []
    for tid in range(1, 30):
        n = int(rng.integers(1, 30))
        vals = _tricky_values(rng, 6 * n)
        for k in range(n):
            vals[6 * k + 5] = [f"{10 * k}", f"{10 * k + 0.04:.2f}", f"{10 * k + 1:.1e}",
                               repr(10 * k + 0.1 + 0.2), f"+{10 * k + 2}"][k % 5] if k else "-0"
        sep = ["; ", ";", " ;\t", ";  "][tid % 4]
        body.append(sep.join([str(tid), "Car", "1.5", "2"] + vals) + (sep if tid % 3 else ""))
    f = tmp_path / "odd.csv"
    f.write_text(HEAD + "\n".join(body) + "\n")
    slow = []
    exact = pn._parse_line
    monkeypatch.setattr(pn, "_parse_line", lambda ln: slow.append(ln) or exact(ln))
    tr = read_pneuma_csv(f, kernel=True, max_gap=None, check_ranges=False)
    assert slow == [] and len(tr) == 29
    _assert_bits_equal(tr, _exact_frames(f))
    _assert_same(tr, read_pneuma_csv(f, kernel=False, max_gap=None, check_ranges=False))


@pytest.mark.parametrize("sep", ["; ", ";"])
def test_kernel_and_numpy_same_errors(tmp_path, sep):
    """Every malformed or out-of-range line: the same message in strict mode, the same
    skips and messages otherwise."""
    cases = {**{k: v[0] for k, v in BAD_LINES.items()}, **{k: v[0] for k, v in
                                                          RANGE_LINES.items()}}
    for case, bad in sorted(cases.items()):
        f = tmp_path / PERIOD_NAME
        text = HEAD + _line(1, "Car", _frames(3)) + bad + _line(2, "Bus", _frames(2, t0=1799.0))
        f.write_text(text.replace("; ", sep))
        for strict in (True, False):
            k, n = _both(f, strict=strict)
            _assert_same(k, n)
            assert isinstance(k, str) == strict, case


def test_kernel_and_numpy_same_on_mixed_file(tmp_path):
    f = _mixed_file(tmp_path)
    for kw in ({"strict": True}, {"strict": False}, {"strict": False, "max_gap": None},
               {"strict": False, "max_gap": 0.03}, {"strict": False, "check_ranges": False}):
        _assert_same(*_both(f, **kw))


def test_kernel_and_numpy_same_when_store_is_full(tmp_path):
    """Frames shorter than 32 bytes overflow the column store: later lines go to the other
    tiers with either decoder."""
    lines = [f"{i}; Car; 1; 2; " + "; ".join(f"1;2;3;0;0;{k}" for k in range(40)) + "\n"
             for i in range(1, 30)]
    f = tmp_path / "tiny.csv"
    f.write_text(HEAD + "".join(lines))
    k, n = _both(f, check_ranges=False, max_gap=None)
    _assert_same(k, n)
    assert k.n_points == 29 * 40 and k.time[-1] == 39.0


def test_kernel_and_numpy_same_at_map_end(tmp_path):
    """Last line ending at the last byte of a memory-mapped file, in every way it may end;
    also where the file fills whole pages (a read past its end would fault)."""
    import mmap

    f = write_pneuma_csv(tmp_path / "m.csv", _random_tracks(12, seed=6))
    raw = f.read_bytes()
    assert len(raw) > 8192
    head, first, rest = raw.split(b"\n", 2)
    for tail in (b"", b"\n", b"; ", b";", b"5", b"5;", b"\r\n", b"e1", b"x", b"; -"):
        body = rest.rstrip(b"; \n") + tail
        for page in (False, True):
            pad = (-(len(head) + len(first) + len(body) + 2)) % mmap.PAGESIZE if page else 0
            f.write_bytes(b"\n".join([head, first + b" " * pad, body]))  # blanks: trimmed
            assert not page or f.stat().st_size % mmap.PAGESIZE == 0
            _assert_same(*_both(f))
            _assert_same(*_both(f, strict=False))


_FIELD = st.one_of(
    st.sampled_from(["37.977391", "-0.0518", "4.9178", "0", "-0", "1e3", "+2.5", ".5", "5.",
                     "0.30000000000000004", "12345678901234567890", "9e999", "nan", "", "x",
                     "1_0", " 3 ", "- 1", "-.5e-3"]),
    st.floats(-1e6, 1e6).map(repr), st.floats(0, 300).map(lambda x: f"{x:.4f}"))


@st.composite
def _lines(draw):
    n = draw(st.integers(1, 6))
    out = []
    for i in range(n):
        k = draw(st.integers(0, 4))
        fields = draw(st.lists(_FIELD, min_size=6 * k, max_size=6 * k))
        if draw(st.booleans()):  # increasing times, usually
            t0 = draw(st.sampled_from([0.0, 0.5, 1799.0, -1.0]))
            for j in range(k):
                fields[6 * j + 5] = f"{t0 + draw(st.sampled_from([0.04, 0.5, 1.5])) * j:.2f}"
        if draw(st.integers(0, 9)) == 0 and fields:  # a group cut short
            fields.pop()
        sep = draw(st.sampled_from(["; ", ";", " ; ", ";\t"]))
        end = draw(st.sampled_from(["", sep, sep + " ", ";;"]))
        tid = draw(st.sampled_from([str(10 + i), "1", "x"]))
        typ = draw(st.sampled_from(["Car", "Bus", "Pedestrian", "Tram"]))
        out.append(sep.join([tid, typ, "1.5", "20.0", *fields]) + end)
    return out


@settings(max_examples=120, deadline=None)
@given(lines=_lines(), eol=st.sampled_from(["\n", "\r\n"]))
def test_kernel_and_numpy_same_property(tmp_path_factory, lines, eol):
    """Random lines, valid or not: both decoders read the same in every mode."""
    f = tmp_path_factory.mktemp("kprop") / PERIOD_NAME
    f.write_bytes((HEAD.rstrip("\n") + eol + eol.join(lines) + eol).encode())
    for kw in ({"strict": True}, {"strict": False}, {"strict": False, "check_ranges": False,
                                                     "max_gap": None}):
        _assert_same(*_both(f, **kw))
