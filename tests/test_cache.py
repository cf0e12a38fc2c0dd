import json

import numpy as np
import pytest
import torch

from lasil_pyg.data.cache import Cache, CacheManifest, PeriodData, PeriodInfo
from lasil_pyg.roads.schedule import LightSchedule
from lasil_pyg.scene.gathers import light_block, period_tensors


def test_period_roundtrip(tmp_path, toy):
    period, _ = toy
    period.save(tmp_path / "p")
    loaded = PeriodData.load(tmp_path / "p")
    for name in ("pos", "first_step", "route_xy", "prog"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(period, name))
    np.testing.assert_array_equal(loaded.lights.cycle, period.lights.cycle)


def test_window_masks_and_positions(toy):
    period, _ = toy
    v = 0
    step = int(period.first_step[v]) + 3
    pt = period_tensors(period)
    past, past_mask, future, future_mask = (t.numpy() for t in pt.window(
        torch.tensor([v]), step, 10, 10))
    assert past_mask[0].sum() == 4 and past_mask[0, -1]
    np.testing.assert_allclose(past[0, -1], period.pos[period.offset[v] + 3])
    assert (past[0][~past_mask[0]] == 0).all()
    assert future_mask[0].all()


def test_validate_names_field(toy):
    period, _ = toy
    period.pos[3, 0] = np.nan
    with pytest.raises(ValueError, match="field pos"):
        period.validate()


def test_light_schedule_state():
    sched = LightSchedule(cycle=[90.0, 0.0], green_start=[10.0, 0.0], green_duration=[40.0, 0.0])
    s = sched.state(np.array([0, 0, 1, -1]), np.array([15.0, 55.0, 15.0, 15.0]))
    np.testing.assert_allclose(s[0], [2, 5, 90, 40])
    np.testing.assert_allclose(s[1], [1, 5, 90, 40])
    np.testing.assert_allclose(s[2:], 0)
    f = light_block(torch.as_tensor(s)).numpy()
    assert f.shape == (4, 6) and f[0, 2] == 1 and f[1, 1] == 1 and f[2, 0] == 1
    # an edge index past the schedule is "no light" (not an IndexError), as -1 is
    np.testing.assert_array_equal(sched.state(np.array([2, 7]), 15.0), 0)
    # tensors in, tensors out: the one implementation the simulator uses
    st = sched.state(torch.tensor([0, 0, 1, -1]), torch.tensor([15.0, 55.0, 15.0, 15.0]))
    assert isinstance(st, torch.Tensor) and np.array_equal(st.numpy(), s)


def test_period_tensors_share_memory_and_follow_replaced_arrays(toy):
    period, _ = toy
    pt = period_tensors(period)
    assert pt is period_tensors(period)
    assert pt.pos.data_ptr() == period.pos.__array_interface__["data"][0]
    period.prog = period.prog.copy()  # a replaced array: rebuilt on the next use
    assert period_tensors(period) is not pt
    import pickle

    again = pickle.loads(pickle.dumps(period))
    assert "_tensors" not in again.__dict__


def test_old_cache_format_is_refused_with_instructions(tmp_path, toy):
    period, _ = toy
    period.save(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "meta.json").read_text())
    meta["format"] = 1
    (tmp_path / "p" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="cache format 1.*prepare the cache again"):
        PeriodData.load(tmp_path / "p")
    m = CacheManifest(periods=[PeriodInfo("a", "d", "train", "a.csv", 1, 10)], network="n.net.xml")
    m.save(tmp_path / "manifest.json")
    raw = json.loads((tmp_path / "manifest.json").read_text())
    assert raw["feature_layout"] == {"version": 1}  # the arrays serve every layout size
    raw["format"] = 1
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="cache format 1.*lasil-pyg prepare"):
        CacheManifest.load(tmp_path)


def test_manifest_rejects_other_types(tmp_path):
    m = CacheManifest(periods=[PeriodInfo("a", "d", "train", "a.csv", 1, 10)], network="n.net.xml")
    m.save(tmp_path / "manifest.json")
    assert CacheManifest.load(tmp_path).split("train") == ["a"]
    raw = json.loads((tmp_path / "manifest.json").read_text())
    raw["vehicle_types"] = ["car"]
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="vehicle_types"):
        Cache(tmp_path)
