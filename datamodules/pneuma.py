"""Lightning data over a prepared cache: expert scene graphs drawn at (period, step).

:class:`PneumaDataModule` reads the cache manifest's split (training days vs the test day),
builds :class:`ExpertSceneDataset` objects that turn an index into an expert scene graph
(:func:`lasil_pyg.scene.scene_from_period`), optionally cropped to a spatial window around a
random vehicle so graph size stays bounded, and serves them with PyG loaders.

The data module owns the scene settings (``n_past`` ... ``edge_heading``, :data:`SCENE_KEYS`,
the fields of :class:`~lasil_pyg.scene.SceneConfig` but the origin noise): ``lasil-pyg fit``
links them to the model's arguments of the same names (:mod:`lasil_pyg.train_cli`), so they
are configured once, as ``data.n_past`` etc.

The road surface the simulator needs (rollout and closed-loop validation callbacks) is
:attr:`PneumaDataModule.surface`: the cache's SUMO network loaded lazily with
:meth:`lasil_pyg.roads.network.RoadNetwork.load`. It is a plain attribute, so tests and
toy set-ups inject any :class:`~lasil_pyg.roads.surface.RoadSurface` (e.g.
:class:`lasil_pyg.data.toy.StraightRoad`) with ``dm.surface = StraightRoad()``.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import Dataset
from torch_geometric.data import Data
from torch_geometric.loader import DataLoader

from lasil_pyg.data.cache import Cache, CacheManifest, PeriodData, PeriodInfo
from lasil_pyg.features import FeatureLayout
from lasil_pyg.scene import SceneConfig

SCENE_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(SceneConfig)
                                    if f.name != "origin_noise_std")
"""Scene settings owned by :class:`PneumaDataModule` and linked to the model by the CLI
(``n_past``, ``n_future``, ``n_waypoints``, ``waypoint_spacing``, ``radius``,
``max_neighbors``, ``self_loop``, ``edge_heading``). The origin noise is the model's: expert
scenes are built in clean frames and the model perturbs them itself."""


def active_counts(period: PeriodData) -> np.ndarray:
    """[n_total_steps] number of vehicles observed at each step (vectorised sweep)."""
    delta = np.zeros(period.n_total_steps + 1, dtype=np.int64)
    np.add.at(delta, np.asarray(period.first_step, dtype=np.int64), 1)
    np.add.at(delta, np.asarray(period.last_step, dtype=np.int64) + 1, -1)
    return np.cumsum(delta)[:-1]


def positions_at(period: PeriodData, veh: np.ndarray, step: int) -> np.ndarray:
    """[n, 2] recorded positions of vehicles ``veh`` (all observed at ``step``)."""
    return np.asarray(period.pos[period.offset[veh] + (step - period.first_step[veh])])


def crop_agents(period: PeriodData, step: int, centre: np.ndarray, radius: float | None,
                max_agents: int | None) -> np.ndarray:
    """Vehicles observed at ``step`` within ``radius`` m of ``centre`` [2], nearest first,
    at most ``max_agents`` (``None`` = no limit)."""
    active = period.active_at(step)
    d = np.linalg.norm(positions_at(period, active, step) - centre, axis=1)
    order = np.argsort(d, kind="stable")
    if radius is not None:
        order = order[d[order] <= radius]
    if max_agents is not None:
        order = order[:max_agents]
    return np.sort(active[order])


class ExpertSceneDataset(Dataset):
    """Expert scenes at every ``stride``-th step of a list of periods.

    Item ``i`` is the scene of one ``(period, step)`` pair (steps with at least
    ``min_agents`` vehicles, far enough from the period's ends to have a full past/future
    window). With ``crop_radius``, the scene holds only the vehicles within that radius of
    a random observed vehicle (and at most ``max_agents`` nearest to it).

    Randomness (crop centre, anything random in the scene builder) comes from a
    ``torch.Generator`` seeded from ``seed`` and the index when ``seed`` is given
    (validation: the same item every time), else from the global torch RNG (training: made
    deterministic by ``seed_everything(workers=True)``).
    """

    def __init__(self, periods: list[PeriodData], scene_cfg: Any, stride: int = 1,
                 crop_radius: float | None = None, max_agents: int | None = None,
                 min_agents: int = 1, max_items: int | None = None, seed: int | None = None):
        if stride < 1:
            raise ValueError(f"ExpertSceneDataset: stride must be >= 1, got {stride}")
        self.periods = list(periods)
        self.scene_cfg = scene_cfg
        self.crop_radius = crop_radius
        self.max_agents = max_agents
        self.seed = seed
        lo, hi_pad = int(scene_cfg.n_past) - 1, int(scene_cfg.n_future)
        rows = []
        for p, period in enumerate(self.periods):
            steps = np.arange(lo, period.n_total_steps - hi_pad, stride)
            if len(steps) == 0:
                continue
            steps = steps[active_counts(period)[steps] >= min_agents]
            rows.append(np.stack([np.full(len(steps), p), steps], axis=1))
        index = np.concatenate(rows) if rows else np.zeros((0, 2), dtype=np.int64)
        if max_items is not None and len(index) > max_items:
            # evenly spaced, deterministic subset (validation / test)
            index = index[np.linspace(0, len(index) - 1, max_items).round().astype(np.int64)]
        self.index = index.astype(np.int64)

    def __len__(self) -> int:
        return len(self.index)

    def _generator(self, i: int) -> torch.Generator:
        g = torch.Generator()
        if self.seed is None:
            g.manual_seed(int(torch.randint(0, 2**62, (1,)).item()))
        else:
            g.manual_seed(int(self.seed) * 1_000_003 + int(i))
        return g

    def __getitem__(self, i: int) -> Data:
        from lasil_pyg.scene import scene_from_period

        p, step = (int(v) for v in self.index[i])
        period = self.periods[p]
        g = self._generator(i)
        agents = None
        if self.crop_radius is not None or self.max_agents is not None:
            active = period.active_at(step)
            centre_veh = active[int(torch.randint(len(active), (1,), generator=g))]
            centre = positions_at(period, np.array([centre_veh]), step)[0]
            agents = crop_agents(period, step, centre, self.crop_radius, self.max_agents)
        scene = scene_from_period(period, step, self.scene_cfg, generator=g, agents=agents)
        scene.period_index = torch.tensor([p])
        scene.step = torch.tensor([step])
        return scene


class PneumaDataModule(pl.LightningDataModule):
    """Expert scenes from a prepared cache (``lasil-pyg prepare`` or the synthetic town).

    Args:
        cache_dir: the prepared cache directory (holds ``manifest.json``).
        batch_size: scenes per training batch.
        crop_radius: keep only vehicles within this radius (m) of a random vehicle;
            ``None`` = whole-network scenes (the paper's setting).
        max_agents: at most this many vehicles per scene (nearest to the crop centre).
        train_stride: use every ``train_stride``-th step of the training periods.
        val_stride / val_max_scenes: validation scenes (deterministic subset).
        val_split: where validation scenes come from when ``val_periods`` is not given:
            ``'auto'`` (default): the manifest's ``'val'`` periods if it has any, else the
            last training day is held out of training (its last period when there is one
            training day only). Validation never sees the test day, which only
            ``lasil-pyg evaluate`` touches (``ModelCheckpoint`` picks "best" on validation).
            Any other value names a manifest split to validate on.
        val_periods: explicit period ids held out of training for validation.
        test_split: manifest split for ``trainer.test``.
        num_workers: loader worker processes (0 = in the main process).
        pin_memory: pin host memory; ``None`` = only when the trainer runs on CUDA.
        min_agents: only steps with at least this many observed vehicles.
        surface_class, surface_kwargs: a dotted class path (and its keyword arguments) of the
            road surface used by rollouts instead of the cache's network (see
            :attr:`surface`).
        n_past, n_future, n_waypoints, waypoint_spacing, radius, max_neighbors, self_loop,
            edge_heading: the scene settings (:data:`SCENE_KEYS`, see
            :class:`~lasil_pyg.scene.SceneConfig`); ``lasil-pyg fit`` links each to the
            model's argument of the same name. The model's checkpoint stores them too, so it
            alone rebuilds the layout for simulation.

    Attribute :attr:`scene_cfg`: the :class:`~lasil_pyg.scene.SceneConfig` of the expert
    scenes (these settings, no origin noise); assignable (e.g. ``dm.scene_cfg =
    module.expert_scene_cfg``), which replaces the arguments.
    """

    def __init__(self, cache_dir: str, batch_size: int = 4, crop_radius: float | None = None,
                 max_agents: int | None = None, train_stride: int = 1, val_stride: int = 25,
                 val_max_scenes: int = 64, val_split: str = "auto",
                 val_periods: list[str] | None = None, test_split: str = "test",
                 num_workers: int = 0, pin_memory: bool | None = None,
                 min_agents: int = 2, surface_class: str | None = None,
                 surface_kwargs: dict[str, Any] | None = None,
                 n_past: int = 10, n_future: int = 10, n_waypoints: int = 30,
                 waypoint_spacing: float = 3.0, radius: float = 20.0, max_neighbors: int = 6,
                 self_loop: bool = True, edge_heading: bool = False):
        super().__init__()
        from lasil_pyg.validation import require_float, require_int

        for name, value, lo in (("batch_size", batch_size, 1), ("train_stride", train_stride, 1),
                                ("val_stride", val_stride, 1),
                                ("val_max_scenes", val_max_scenes, 1),
                                ("num_workers", num_workers, 0), ("min_agents", min_agents, 1),
                                ("n_past", n_past, 2), ("n_future", n_future, 1),
                                ("n_waypoints", n_waypoints, 1),
                                ("max_neighbors", max_neighbors, 0)):
            require_int(value, f"data.{name}", lo)
        require_int(max_agents, "data.max_agents", 1, optional=True)
        require_float(crop_radius, "data.crop_radius", 0.0, lo_open=True, optional=True)
        require_float(radius, "data.radius", 0.0)
        require_float(waypoint_spacing, "data.waypoint_spacing", 0.0, lo_open=True)
        self.save_hyperparameters()
        self._scene_cfg = SceneConfig(n_past=n_past, n_future=n_future, n_waypoints=n_waypoints,
                                      waypoint_spacing=waypoint_spacing, radius=radius,
                                      max_neighbors=max_neighbors, self_loop=self_loop,
                                      edge_heading=edge_heading)
        self.cache_dir = Path(cache_dir)
        self.batch_size = int(batch_size)
        self.crop_radius = crop_radius
        self.max_agents = max_agents
        self.train_stride = train_stride
        self.val_stride = val_stride
        self.val_max_scenes = val_max_scenes
        self.val_split = val_split
        self.val_period_ids = list(val_periods) if val_periods else None
        self.test_split = test_split
        self.num_workers = int(num_workers)
        self.pin_memory = pin_memory
        self.min_agents = int(min_agents)
        self.surface_class = surface_class
        self.surface_kwargs = dict(surface_kwargs or {})
        self.cache: Cache | None = None
        self.train_periods: list[PeriodData] = []
        self.val_periods: list[PeriodData] = []
        self.test_periods: list[PeriodData] = []
        self.train_dataset: ExpertSceneDataset | None = None
        self.val_dataset: ExpertSceneDataset | None = None
        self.test_dataset: ExpertSceneDataset | None = None
        self._surface = None

    # ------------------------------------------------------------------ scene
    @property
    def scene_cfg(self) -> SceneConfig:
        """The :class:`~lasil_pyg.scene.SceneConfig` expert scenes are built with."""
        return self._scene_cfg

    @scene_cfg.setter
    def scene_cfg(self, value: SceneConfig) -> None:
        self._scene_cfg = value

    # ------------------------------------------------------------------ surface
    @property
    def surface(self):
        """The drivable surface for rollouts, built on first use.

        ``surface_class`` given: that class, instantiated with ``surface_kwargs``; else the
        cache manifest's ``extra['surface']`` (``{"class_path", "init_args"}``, written by
        :func:`make_toy_cache`); else the cache's SUMO network
        (:meth:`lasil_pyg.roads.network.RoadNetwork.load`). Assign any
        :class:`~lasil_pyg.roads.surface.RoadSurface` to override.
        """
        if self._surface is None:
            spec = None
            if self.surface_class:
                spec = {"class_path": self.surface_class, "init_args": self.surface_kwargs}
            else:
                spec = self._cache().manifest.extra.get("surface")
            if spec:
                self._surface = _instantiate(spec["class_path"], spec.get("init_args") or {})
            else:
                from lasil_pyg.roads.network import RoadNetwork

                self._surface = RoadNetwork.load(self._cache().network_path)
        return self._surface

    @surface.setter
    def surface(self, value) -> None:
        self._surface = value

    # ------------------------------------------------------------------ setup
    def _cache(self) -> Cache:
        if self.cache is None:
            self.cache = Cache(self.cache_dir)  # checks format, vehicle types, layout version
        return self.cache

    def prepare_data(self) -> None:
        # Nothing to download or convert: the cache is prepared by `lasil-pyg prepare`.
        # Only fail early (and cheaply) when it is missing.
        if not (self.cache_dir / "manifest.json").is_file():
            raise FileNotFoundError(f"{self.cache_dir}/manifest.json: no prepared cache; run "
                                    "`lasil-pyg prepare` (or `lasil-pyg synth`) first")

    def check_layout(self, scene_cfg) -> None:
        """Raise when the cache's stored feature layout differs from the scene config's."""
        cache = self._cache()
        want = FeatureLayout(n_past=scene_cfg.n_past, n_future=scene_cfg.n_future,
                             n_waypoints=scene_cfg.n_waypoints,
                             edge_heading=bool(getattr(scene_cfg, "edge_heading", False)))
        stored = dict(cache.manifest.feature_layout)
        # edge features are computed at scene time, not stored in the cache
        stored["edge_heading"] = want.edge_heading
        want.check_compatible(stored, f"{cache.root}/manifest.json (cache vs model config)")

    def _periods(self, ids: list[str]) -> list[PeriodData]:
        cache = self._cache()
        return [cache.period(pid) for pid in ids]

    def setup(self, stage: str | None = None) -> None:
        cache = self._cache()
        cfg = self.scene_cfg
        self.check_layout(cfg)
        known = cache.period_ids()
        train_ids = cache.period_ids("train")
        if self.val_period_ids:
            unknown = [p for p in self.val_period_ids if p not in known]
            if unknown:
                raise ValueError(f"data.val_periods: {unknown} not in {cache.root}/manifest.json "
                                 f"(known: {known})")
            train_ids = [p for p in train_ids if p not in self.val_period_ids]
            val_ids = list(self.val_period_ids)
        elif self.val_split == "auto":
            train_ids, val_ids = held_out_validation(cache)
        else:
            val_ids = cache.period_ids(self.val_split)
            train_ids = [p for p in train_ids if p not in val_ids]
        if stage in (None, "fit"):
            if not train_ids:
                raise ValueError(f"{cache.root}/manifest.json: the training split is empty "
                                 f"(no period with split 'train' left; periods: {known})")
            self.train_periods = self._periods(train_ids)
            self.train_dataset = ExpertSceneDataset(
                self.train_periods, cfg, stride=self.train_stride, crop_radius=self.crop_radius,
                max_agents=self.max_agents, min_agents=self.min_agents)
            if len(self.train_dataset) < self.batch_size:
                raise ValueError(f"{cache.root}: only {len(self.train_dataset)} training scenes "
                                 f"(< batch_size {self.batch_size}); periods too short or empty")
        if stage in (None, "fit", "validate"):
            self.val_periods = self._periods(val_ids)
            self.val_dataset = self._eval_dataset(self.val_periods)
        if stage in (None, "test"):
            self.test_periods = self._periods(cache.period_ids(self.test_split))
            if not self.test_periods:
                raise ValueError(f"{cache.root}/manifest.json: split {self.test_split!r} is empty")
            self.test_dataset = self._eval_dataset(self.test_periods)

    def _eval_dataset(self, periods: list[PeriodData]) -> ExpertSceneDataset:
        return ExpertSceneDataset(periods, self.scene_cfg, stride=self.val_stride,
                                  crop_radius=self.crop_radius, max_agents=self.max_agents,
                                  min_agents=self.min_agents, max_items=self.val_max_scenes,
                                  seed=0)

    # ------------------------------------------------------------------ loaders
    def _pin(self) -> bool:
        if self.pin_memory is not None:
            return bool(self.pin_memory)
        from lightning.pytorch.accelerators import CUDAAccelerator

        acc = getattr(self.trainer, "accelerator", None) if self.trainer else None
        return isinstance(acc, CUDAAccelerator)

    def _loader(self, dataset, shuffle: bool, drop_last: bool) -> DataLoader:
        return DataLoader(dataset, batch_size=self.batch_size, shuffle=shuffle,
                          drop_last=drop_last, num_workers=self.num_workers,
                          pin_memory=self._pin(), persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        if self.train_dataset is None:
            self.setup("fit")
        return self._loader(self.train_dataset, shuffle=True, drop_last=True)

    def val_dataloader(self):
        if self.val_dataset is None or len(self.val_dataset) == 0:
            return []
        return self._loader(self.val_dataset, shuffle=False, drop_last=False)

    def test_dataloader(self) -> DataLoader:
        if self.test_dataset is None:
            self.setup("test")
        return self._loader(self.test_dataset, shuffle=False, drop_last=False)


def held_out_validation(cache: Cache) -> tuple[list[str], list[str]]:
    """``(train ids, validation ids)`` of a cache: the manifest's ``'val'`` split when it has
    one, else the last training day held out (the last training period when all training
    periods share one day). Test periods are never part of either."""
    train = cache.period_ids("train")
    val = cache.period_ids("val")
    if val:
        return train, val
    day = {p.period_id: p.day for p in cache.manifest.periods}
    days = sorted({day[p] for p in train})
    if len(days) >= 2:
        val = [p for p in train if day[p] == days[-1]]
    elif len(train) >= 2:
        val = train[-1:]
    else:
        return train, []  # a single training period: nothing can be held out
    return [p for p in train if p not in val], val


def _instantiate(class_path: str, init_args: dict):
    module, _, name = class_path.rpartition(".")
    if not module:
        raise ValueError(f"surface class {class_path!r}: expected a dotted path module.Class")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"surface class {class_path!r} cannot be imported: {err}") from err
    return cls(**init_args)


def make_toy_cache(root: str | Path, n_train: int = 2, n_test: int = 1, n_vehicles: int = 30,
                   n_total_steps: int = 200, length: float = 400.0, seed: int = 0) -> Path:
    """Write a prepared cache of :func:`lasil_pyg.data.toy.make_toy_period` periods.

    Periods ``toy0..`` (the first ``n_train`` on training day ``d1``, the rest on test day
    ``d2``). The toy has no SUMO network: the manifest's ``extra['surface']`` names the
    analytic :class:`~lasil_pyg.data.toy.StraightRoad`, which :attr:`PneumaDataModule.surface`
    uses; ``network.net.xml`` is an empty placeholder network. Returns ``root``.
    """
    from lasil_pyg.data.toy import make_toy_period

    root = Path(root)
    (root / "periods").mkdir(parents=True, exist_ok=True)
    infos = []
    for i in range(n_train + n_test):
        pid = f"toy{i}"
        period, _ = make_toy_period(n_vehicles=n_vehicles, n_total_steps=n_total_steps,
                                    length=length, seed=seed + i, period_id=pid)
        period.save(root / "periods" / pid)
        train = i < n_train
        infos.append(PeriodInfo(period_id=pid, day="d1" if train else "d2",
                                split="train" if train else "test", raw_file=f"{pid}.csv",
                                n_vehicles=period.n_vehicles, n_total_steps=n_total_steps))
    (root / "network.net.xml").write_text('<net version="1.16"/>\n')
    CacheManifest(periods=infos, network="network.net.xml",
                  extra={"surface": {"class_path": "lasil_pyg.data.toy.StraightRoad",
                                     "init_args": {"length": length}}}).save(
        root / "manifest.json")
    return root
