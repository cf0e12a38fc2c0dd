"""An interrupted evaluation resumes: finished (method, seed) results are stored at once and
taken back only under the same cache, settings, seed and method fingerprint."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_evaluate import _replay, grid_cache  # noqa: F401  (the fixture)

from lasil_pyg import evaluate as ev
from lasil_pyg.eval_store import ResultStore, fingerprint

CFG = ev.EvalConfig(n_scenes=2, n_rollouts=2, short_s=4.0, long_s=20.0)


def _counted(net, fp="replay-v1"):
    """The log replay as a method with a fingerprint, counting its rollouts."""
    inner = _replay(net)
    calls = []

    def rollout(period, start, n, seed):
        calls.append((period.period_id, start, n, seed))
        return inner(period, start, n, seed)

    rollout.fingerprint = {"kind": "test", "id": fp}
    return rollout, calls


def _assert_same(a: ev.MethodResult, b: ev.MethodResult) -> None:
    assert a.short == b.short and a.long.keys() == b.long.keys()
    for k in a.long:
        assert a.long[k] == b.long[k] or (np.isnan(a.long[k]) and np.isnan(b.long[k])), k
    assert [tuple(x) for x in a.runtime] == [tuple(x) for x in b.runtime]
    for group in ("maps", "rec_maps", "samples", "example"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert ga.keys() == gb.keys(), group
        for k in ga:
            if isinstance(ga[k], np.ndarray):
                np.testing.assert_array_equal(ga[k], gb[k])
                assert ga[k].dtype == gb[k].dtype
            else:
                assert ga[k] == gb[k]


def test_resume_takes_back_finished_results_without_rollouts(grid_cache, tmp_path):  # noqa: F811
    cache, net = grid_cache
    fn, calls = _counted(net)
    store = ResultStore(tmp_path / "partial")
    res1, det1 = ev.evaluate_methods(cache, {"w/o LQR": fn}, net, "all", [0, 1], CFG,
                                     log=None, store=store)
    assert calls and len(list((tmp_path / "partial").glob("*.json"))) == 2
    calls.clear()
    res2, det2 = ev.evaluate_methods(cache, {"w/o LQR": fn}, net, "all", [0, 1], CFG,
                                     log=None, store=ResultStore(tmp_path / "partial",
                                                                 resume=True))
    assert calls == []
    assert json.dumps(res1, sort_keys=True) == json.dumps(res2, sort_keys=True)
    for a, b in zip(det1["w/o LQR"], det2["w/o LQR"]):
        _assert_same(a, b)
    assert det2["w/o LQR"][0].example["period"] == det1["w/o LQR"][0].example["period"]
    # without --resume everything is computed (and stored again)
    ev.evaluate_methods(cache, {"w/o LQR": fn}, net, "long", [0], CFG, log=None, store=store)
    assert calls


@pytest.mark.parametrize("change", ["cfg", "seed_set", "method", "protocol"])
def test_stale_results_are_computed_again(grid_cache, tmp_path, change):  # noqa: F811
    cache, net = grid_cache
    fn, calls = _counted(net)
    ev.evaluate_methods(cache, {"m": fn}, net, "long", [0], CFG, log=None,
                        store=ResultStore(tmp_path / "partial"))
    calls.clear()
    cfg, protocol, seeds = CFG, "long", [0]
    if change == "cfg":
        cfg = ev.EvalConfig(n_scenes=2, n_rollouts=2, short_s=4.0, long_s=16.0)
    elif change == "method":  # e.g. another checkpoint
        fn, calls = _counted(net, fp="replay-v2")
    elif change == "protocol":
        protocol = "all"
    else:
        seeds = [1]
    ev.evaluate_methods(cache, {"m": fn}, net, protocol, seeds, cfg, log=None,
                        store=ResultStore(tmp_path / "partial", resume=True))
    assert calls, f"a changed {change} must not reuse the stored result"


def test_interrupted_run_resumes_with_the_rest(grid_cache, tmp_path):  # noqa: F811
    cache, net = grid_cache
    done, done_calls = _counted(net)
    second, second_calls = _counted(net, fp="second")

    def interrupted(period, start, n, seed):
        raise KeyboardInterrupt

    interrupted.fingerprint = second.fingerprint
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate_methods(cache, {"a": done, "b": interrupted}, net, "long", [0], CFG,
                            log=None, store=ResultStore(tmp_path / "partial"))
    done_calls.clear()
    res, _ = ev.evaluate_methods(cache, {"a": done, "b": second}, net, "long", [0], CFG,
                                 log=None, store=ResultStore(tmp_path / "partial", resume=True))
    assert done_calls == [] and second_calls
    assert res["a"]["long"]["density_rmse"] == [0.0] == res["b"]["long"]["density_rmse"]


def test_methods_without_fingerprint_are_not_stored(grid_cache, tmp_path):  # noqa: F811
    cache, net = grid_cache
    ev.evaluate_methods(cache, {"log": _replay(net)}, net, "long", [0], CFG, log=None,
                        store=ResultStore(tmp_path / "partial"))
    assert not (tmp_path / "partial").exists()


def test_damaged_stored_result_is_an_error_naming_the_file(grid_cache, tmp_path):  # noqa: F811
    cache, net = grid_cache
    fn, _ = _counted(net)
    ev.evaluate_methods(cache, {"m": fn}, net, "long", [0], CFG, log=None,
                        store=ResultStore(tmp_path / "partial"))
    js, npz = ResultStore(tmp_path / "partial").paths("m", 0)
    good = js.read_text()
    js.write_text(good[: len(good) // 2])
    with pytest.raises(ValueError, match=js.name):
        ev.evaluate_methods(cache, {"m": fn}, net, "long", [0], CFG, log=None,
                            store=ResultStore(tmp_path / "partial", resume=True))
    js.write_text(good)
    npz.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match=npz.name):
        ev.evaluate_methods(cache, {"m": fn}, net, "long", [0], CFG, log=None,
                            store=ResultStore(tmp_path / "partial", resume=True))


def test_fingerprint_sees_dataclass_fields_not_key_order():
    a = fingerprint(cfg=CFG, method={"x": 1, "y": [1, 2]})
    assert a == fingerprint(method={"y": [1, 2], "x": 1}, cfg=CFG)
    assert a != fingerprint(cfg=ev.EvalConfig(n_scenes=3, n_rollouts=2, short_s=4.0,
                                              long_s=20.0), method={"x": 1, "y": [1, 2]})


def test_changed_period_file_changes_the_cache_fingerprint(grid_cache):  # noqa: F811
    cache, _ = grid_cache
    before = ev.cache_fingerprint(cache)
    pid = cache.period_ids("test")[0]
    f = next(p for p in sorted((cache.root / "periods" / pid).rglob("*")) if p.is_file())
    f.write_bytes(f.read_bytes() + b"\0")
    assert ev.cache_fingerprint(cache) != before
