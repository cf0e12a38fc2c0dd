"""PneumaDataModule over a toy prepared cache, expert scene sampling, learner replay buffer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch, Data

from lasil_pyg.data.toy import StraightRoad, make_toy_period
from lasil_pyg.datamodules.pneuma import (
    ExpertSceneDataset,
    PneumaDataModule,
    active_counts,
    crop_agents,
    make_toy_cache,
)
from lasil_pyg.datamodules.replay import LearnerReplayBuffer
from lasil_pyg.scene import SceneConfig


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return make_toy_cache(tmp_path_factory.mktemp("cache"), n_train=2, n_test=1, n_vehicles=20,
                          n_total_steps=120)


def _dm(cache_dir, **kw) -> PneumaDataModule:
    dm = PneumaDataModule(str(cache_dir), **kw)
    dm.scene_cfg = SceneConfig()
    return dm


# ------------------------------------------------------------------ replay buffer
def _scene(n: int, e: int = 3) -> Data:
    return Data(past=torch.randn(n, 10, 2), past_mask=torch.ones(n, 10, dtype=torch.bool),
                ctx=torch.randn(n, 104), edge_index=torch.randint(max(n, 1), (2, e if n else 0)),
                edge_attr=torch.randn(e if n else 0, 2), future=torch.randn(n, 10, 2), num_nodes=n)


def test_buffer_add_sample_capacity_and_state():
    buf = LearnerReplayBuffer(capacity=3)
    assert buf.add([_scene(2), _scene(0), _scene(4), _scene(5), _scene(1)]) == 4  # empty skipped
    assert len(buf) == 3  # oldest dropped
    assert [int(s.num_nodes) for s in buf._scenes] == [4, 5, 1]
    assert "future" not in buf._scenes[0]  # learner scenes keep only what the VAE needs
    g = torch.Generator().manual_seed(0)
    b = buf.sample(2, g)
    assert isinstance(b, Batch) and b.num_graphs == 2
    assert buf.sample(7, g).num_graphs == 7  # with replacement when larger than the buffer
    b1 = buf.sample(2, torch.Generator().manual_seed(5))
    b2 = buf.sample(2, torch.Generator().manual_seed(5))
    assert torch.equal(b1.past, b2.past)
    other = LearnerReplayBuffer(1)
    other.load_state_dict(buf.state_dict())
    assert len(other) == 3 and other.capacity == 3 and other.n_agents == buf.n_agents
    assert buf.refill([_scene(2)]) == 1 and len(buf) == 1 and buf.n_fills == 1


def test_buffer_errors():
    buf = LearnerReplayBuffer(4)
    with pytest.raises(RuntimeError, match="empty"):
        buf.sample(1)
    bad = _scene(2)
    del bad.ctx
    with pytest.raises(KeyError, match="ctx"):
        buf.add([bad])
    with pytest.raises(ValueError, match="capacity"):
        LearnerReplayBuffer(0)


# ------------------------------------------------------------------ sampling helpers
def test_active_counts_and_crop():
    period, _ = make_toy_period(n_vehicles=15, n_total_steps=100, seed=3)
    counts = active_counts(period)
    brute = [len(period.active_at(s)) for s in range(period.n_total_steps)]
    assert counts.tolist() == brute
    step = int(np.argmax(counts))
    active = period.active_at(step)
    centre = period.pos[period.offset[active[0]] + step - period.first_step[active[0]]]
    agents = crop_agents(period, step, centre, radius=30.0, max_agents=3)
    assert 1 <= len(agents) <= 3 and active[0] in agents
    assert set(agents) <= set(active)


def test_dataset_items_are_scenes_and_crop_bounds_size(cache_dir):
    dm = _dm(cache_dir, batch_size=2, crop_radius=25.0, max_agents=5)
    dm.setup("fit")
    ds = dm.train_dataset
    assert isinstance(ds, ExpertSceneDataset) and len(ds) > 0
    sizes = []
    for i in range(0, len(ds), max(1, len(ds) // 8)):
        d = ds[i]
        sizes.append(d.num_nodes)
        for key in ("past", "past_mask", "ctx", "future", "future_mask", "edge_index",
                    "edge_attr", "origin", "heading"):
            assert key in d, key
    assert max(sizes) <= 5 and min(sizes) >= 1
    # validation items are deterministic (same crop every time)
    v = dm.val_dataset
    assert torch.equal(v[0].past, v[0].past) and torch.equal(v[0].agent, v[0].agent)


def test_setup_split_loaders_and_surface(cache_dir):
    dm = _dm(cache_dir, batch_size=3, crop_radius=40.0, val_max_scenes=5)
    dm.prepare_data()
    dm.setup("fit")
    # validation holds a training period out (one training day: its last period); the test
    # day (toy2) is never seen by fit
    assert [p.period_id for p in dm.train_periods] == ["toy0"]
    assert [p.period_id for p in dm.val_periods] == ["toy1"]
    assert len(dm.val_dataset) <= 5
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, Batch) and batch.num_graphs == 3
    assert isinstance(dm.surface, StraightRoad)  # from the manifest's toy surface entry
    dm.surface = "injected"
    assert dm.surface == "injected"
    held = _dm(cache_dir, val_periods=["toy1"])
    held.setup("fit")
    assert [p.period_id for p in held.train_periods] == ["toy0"]
    assert [p.period_id for p in held.val_periods] == ["toy1"]
    dm.setup("test")
    assert len(dm.test_dataset) > 0


def test_loader_order_is_seeded(cache_dir):
    def first_agents(seed):
        torch.manual_seed(seed)
        dm = _dm(cache_dir, batch_size=2, crop_radius=30.0)
        dm.setup("fit")
        b = next(iter(dm.train_dataloader()))
        return b.agent.tolist(), b.step.tolist()

    assert first_agents(1) == first_agents(1)


# ------------------------------------------------------------------ bad input
def _edit_manifest(src, dst, fn):
    import shutil

    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    fn(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def test_bad_caches(cache_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="no prepared cache"):
        PneumaDataModule(str(tmp_path / "nothing")).prepare_data()

    def no_train(m):
        for p in m["periods"]:
            p["split"] = "test"

    d = _edit_manifest(cache_dir, tmp_path / "a", no_train)
    with pytest.raises(ValueError, match="training split is empty"):
        _dm(d).setup("fit")

    def old_layout(m):
        m["feature_layout"]["version"] = 0

    d = _edit_manifest(cache_dir, tmp_path / "b", old_layout)
    with pytest.raises(ValueError, match="feature layout mismatch"):
        _dm(d).setup("fit")

    def types(m):
        m["vehicle_types"] = ["car", "truck"]

    d = _edit_manifest(cache_dir, tmp_path / "c", types)
    with pytest.raises(ValueError, match="vehicle_types"):
        _dm(d).setup("fit")

    from lasil_pyg.data.cache import Cache

    stamped = "n_past" in Cache(cache_dir).manifest.feature_layout
    for dm in (PneumaDataModule(str(cache_dir)), PneumaDataModule(str(cache_dir), n_past=8)):
        if dm.hparams.n_past == 10:
            dm.scene_cfg = SceneConfig(n_past=8)  # assigned or as the argument: same check
        if stamped:  # a manifest that stamps the sizes refuses others
            with pytest.raises(ValueError, match="n_past"):
                dm.setup("fit")
        else:  # the layout is the scene config's, whatever the cache
            dm.setup("fit")
            assert dm.train_dataset[0].past.shape[1] == 8
    with pytest.raises(ValueError, match="val_periods"):
        _dm(cache_dir, val_periods=["nope"]).setup("fit")


def test_datamodule_owns_the_scene_settings(cache_dir):
    """The scene settings are the data module's arguments (no model needed to set up)."""
    from lasil_pyg.datamodules.pneuma import SCENE_KEYS

    assert SCENE_KEYS == ("n_past", "n_future", "n_waypoints", "waypoint_spacing", "radius",
                          "max_neighbors", "self_loop", "edge_heading")
    dm = PneumaDataModule(str(cache_dir), batch_size=2, radius=12.0, max_neighbors=3,
                          edge_heading=True)
    assert dm.scene_cfg == SceneConfig(radius=12.0, max_neighbors=3, edge_heading=True)
    assert dm.scene_cfg.origin_noise_std == 0.0  # expert scenes: clean frames
    dm.setup("fit")  # standalone: no trainer, no LightningModule
    batch = next(iter(dm.train_dataloader()))
    assert batch.edge_attr.shape[1] == SceneConfig(edge_heading=True).layout.edge_dim
    with pytest.raises(ValueError, match="data.n_past"):
        PneumaDataModule(str(cache_dir), n_past=1)


def test_validation_holds_out_a_day_distinct_from_the_test_day(tmp_path):
    """The default validation split is the last training day, never the test day."""
    from lasil_pyg.data.cache import Cache, CacheManifest
    from lasil_pyg.datamodules.pneuma import held_out_validation

    root = make_toy_cache(tmp_path / "c", n_train=3, n_test=1, n_vehicles=8, n_total_steps=60)
    man = CacheManifest.load(root / "manifest.json")
    for info, day in zip(man.periods, ("d1", "d1", "d2", "d3")):
        info.day = day
    man.save(root / "manifest.json")
    train, val = held_out_validation(Cache(root))
    assert train == ["toy0", "toy1"] and val == ["toy2"]
    dm = _dm(root)
    dm.setup("fit")
    ids = {p.period_id for p in dm.val_periods}
    assert ids == {"toy2"} and not ids & {"toy3"}
    assert {p.period_id for p in dm.train_periods} == {"toy0", "toy1"}
