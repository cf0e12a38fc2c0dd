"""Trajectory figure: recorded past, VAE-augmented pasts, predicted futures, LQR plans.

Every ``every_n_validations``-th validation, :class:`TrajectoryFigureCallback` takes a fixed
validation scene, picks a few vehicles and draws, in network coordinates,

- the recorded past (black) and recorded future (green, dashed),
- ``n_augment`` VAE-augmented pasts (orange; not for ``bc``),
- the policy's predicted future mean (blue) and a few samples (light blue),
- the post-processed plan the simulator would follow (red): the simulator's own
  :class:`~lasil_pyg.sim.postprocess.PlanPostprocessor` with the run's ``sim_cfg``
  (projection into the route corridor, here the scene's route waypoints, or onto the
  surface in ``'road'`` mode; then LQR smoothing) at the cache's step ``dt``.

The PNG is written to ``<log_dir>/figures/trajectories_step<N>.png`` and logged to the active
logger (``WandbLogger.log_image``, TensorBoard ``add_figure``; CSV keeps the file only).
"""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_only

from lasil_pyg.callbacks.validation import validation_due
from lasil_pyg.constants import STEP_DT


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().cpu().numpy()


class TrajectoryFigureCallback(Callback):
    """PNG of a few vehicles' pasts, augmented pasts, predicted futures and LQR plans.

    Args:
        every_n_validations: draw at every n-th validation epoch.
        n_vehicles: vehicles drawn (the ones with the longest recorded past and future).
        n_augment: VAE-augmented pasts per vehicle.
        n_samples: sampled futures per vehicle.
        scene_index: index of the validation scene used.
        key: logger key / file prefix.
        dt: step length (s) of the plans; None (default) takes the data module's cache
            ``dt`` (``constants.STEP_DT`` without one).
    """

    def __init__(self, every_n_validations: int = 5, n_vehicles: int = 4, n_augment: int = 3,
                 n_samples: int = 3, scene_index: int = 0, key: str = "figures/trajectories",
                 dt: float | None = None):
        self.dt = None if dt is None else float(dt)
        self.every_n_validations = max(1, int(every_n_validations))
        self.n_vehicles = int(n_vehicles)
        self.n_augment = int(n_augment)
        self.n_samples = int(n_samples)
        self.scene_index = int(scene_index)
        self.key = key
        self.n_validations = 0
        self.paths: list[Path] = []

    def _out_dir(self, trainer: pl.Trainer) -> Path:
        base = trainer.log_dir or trainer.default_root_dir
        return Path(base) / "figures"

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module) -> None:
        if not validation_due(self, trainer):
            return
        self._draw(trainer, pl_module)

    @rank_zero_only
    def _draw(self, trainer: pl.Trainer, pl_module) -> None:
        ds = getattr(trainer.datamodule, "val_dataset", None)
        if ds is None or len(ds) == 0:
            return
        scene = ds[min(self.scene_index, len(ds) - 1)]
        surface = getattr(trainer.datamodule, "surface", None) if pl_module.sim_cfg.project \
            else None
        fig = self.figure(pl_module, scene, surface, trainer.datamodule)
        out = self._out_dir(trainer)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"{self.key.replace('/', '_')}_step{trainer.global_step:07d}.png"
        fig.savefig(path, dpi=110)
        self.paths.append(path)
        for logger in trainer.loggers:
            name = type(logger).__name__
            if name == "WandbLogger":
                logger.log_image(key=self.key, images=[str(path)], step=trainer.global_step)
            elif name == "TensorBoardLogger":
                logger.experiment.add_figure(self.key, fig, global_step=trainer.global_step)
        import matplotlib.pyplot as plt

        plt.close(fig)

    def _dt(self, datamodule) -> float:
        """The plans' step: ``dt`` as given, else the data module's cache's, else STEP_DT."""
        if self.dt is not None:
            return self.dt
        cache = getattr(datamodule, "cache", None)
        manifest = getattr(cache, "manifest", None)
        return float(getattr(manifest, "dt", STEP_DT))

    def figure(self, pl_module, scene, surface=None, datamodule=None):
        """Build the matplotlib figure for ``scene`` (a single expert ``Data``)."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        from lasil_pyg.scene import frame_to_world
        from lasil_pyg.sim.postprocess import PlanPostprocessor

        was_training = pl_module.training
        pl_module.eval()
        data = scene.to(pl_module.device)
        score = data.past_mask.sum(1) + data.future_mask.sum(1)
        pick = torch.argsort(score, descending=True, stable=True)[: self.n_vehicles]
        o, h = data.origin, data.heading
        g = torch.Generator(device=pl_module.device).manual_seed(0)
        with torch.no_grad():
            augs = []
            if pl_module.vae is not None:
                for _ in range(self.n_augment):
                    augs.append(frame_to_world(pl_module.vae.augment(data, generator=g), o, h))
            mean, tril = pl_module.policy(data)
            samples = type(pl_module.policy).sample(mean, tril, self.n_samples, g)
            mean_w = frame_to_world(mean, o, h)
            samples_w = [frame_to_world(s, o, h) for s in samples]
            past_w = frame_to_world(data.past, o, h)
            fut_w = frame_to_world(data.future, o, h)
            # the simulator's post-processing (PlanPostprocessor): the scene's route waypoints
            # (from the current position) are the corridor
            lay = pl_module.layout
            wpf = lay.unpack_ctx(data.ctx)["waypoints"]
            corridor = (torch.cat([past_w[:, -1:], frame_to_world(wpf[..., :2], o, h)], 1),
                        torch.cat([wpf[:, :1, 2], wpf[..., 2]], 1))
            post = PlanPostprocessor(pl_module.sim_cfg, self._dt(datamodule), surface)
            plan = post(mean_w, past_w[:, -1], past_w[:, -2], data.past_mask[:, -2:].all(1),
                        None, corridor)
        pl_module.train(was_training)

        fig, axes = plt.subplots(1, len(pick), figsize=(3.6 * max(1, len(pick)), 3.6),
                                 squeeze=False)
        for ax, i in zip(axes[0], pick.tolist()):
            pm, fm = _np(data.past_mask[i]).astype(bool), _np(data.future_mask[i]).astype(bool)
            for k, a in enumerate(augs):
                xy = _np(a[i])[pm]
                ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:orange", alpha=0.7, lw=1,
                        label="VAE-augmented past" if k == 0 else None)
            xy = _np(past_w[i])[pm]
            ax.plot(xy[:, 0], xy[:, 1], "k.-", lw=1.5, label="recorded past")
            xy = _np(fut_w[i])[fm]
            ax.plot(xy[:, 0], xy[:, 1], "g--", lw=1.2, label="recorded future")
            for k, s in enumerate(samples_w):
                xy = _np(s[i])
                ax.plot(xy[:, 0], xy[:, 1], "-", color="lightsteelblue", lw=0.8,
                        label="sampled futures" if k == 0 else None)
            xy = _np(mean_w[i])
            ax.plot(xy[:, 0], xy[:, 1], ".-", color="tab:blue", lw=1.2, label="predicted mean")
            xy = _np(plan[i])
            ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:red", lw=1.5, label="LQR plan")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"agent {int(data.agent[i])}", fontsize=9)
            ax.tick_params(labelsize=7)
        axes[0][0].legend(fontsize=6, loc="best")
        fig.suptitle(f"{pl_module.variant}: step {pl_module.global_step}", fontsize=10)
        fig.tight_layout()
        return fig
