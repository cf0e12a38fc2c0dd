"""Rollout animation: a short closed-loop rollout on a validation period as a GIF.

Every ``every_n_validations``-th validation, :class:`RolloutAnimationCallback` rolls the
current policy out (the run's post-processing, :func:`lasil_pyg.callbacks.learner_rollout`)
for ``rollout_steps`` steps from the middle of the first validation period and draws each
step: simulated vehicles (red) beside their recorded positions (grey) over the road network's
lanes when the surface has them. The GIF goes to ``<log_dir>/figures/rollout_step<N>.gif``
and to the loggers that take media (``WandbLogger.log_video``); CSV keeps the file.

A frame is worth a thousand metrics when a run goes wrong: vehicles leaving their roads,
piling up at a junction or freezing show at a glance.
"""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import numpy as np
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_only

from lasil_pyg.callbacks.rollout import learner_rollout
from lasil_pyg.callbacks.validation import validation_due


def write_rollout_gif(sim: np.ndarray, rec: np.ndarray, path: Path, lanes=None,
                      fps: int = 5, title: str = "") -> Path:
    """Animate ``sim`` / ``rec`` positions ``[T, A, 2]`` (NaN = absent) into a GIF at ``path``.

    ``lanes``: optional list of ``[L_i, 2]`` polylines drawn underneath.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    both = np.concatenate([sim.reshape(-1, 2), rec.reshape(-1, 2)])
    both = both[np.isfinite(both).all(1)]
    if len(both) == 0:
        raise ValueError("write_rollout_gif: no position to draw")
    lo, hi = both.min(0) - 20.0, both.max(0) + 20.0
    fig, ax = plt.subplots(figsize=(5, 5 * (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0) + 0.4))
    for line in lanes or []:
        ax.plot(line[:, 0], line[:, 1], "-", color="0.85", lw=0.8, zorder=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    r = ax.scatter([], [], s=8, c="0.55", label="recorded")
    s = ax.scatter([], [], s=8, c="tab:red", label="simulated")
    ax.legend(loc="upper right", fontsize=7)
    label = ax.set_title(title, fontsize=8)

    def draw(t: int):
        for art, pos in ((r, rec[t]), (s, sim[t])):
            art.set_offsets(pos[np.isfinite(pos).all(1)].reshape(-1, 2))
        label.set_text(f"{title}  t = {t * 0.4:.1f} s")
        return r, s, label

    anim = FuncAnimation(fig, draw, frames=len(sim), blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def _lane_lines(surface, box, limit: int = 3000) -> list:
    """Lane centre lines of a ``RoadNetwork`` surface inside ``box`` (others: none)."""
    shapes = getattr(surface, "lane_shape", None)
    if shapes is None:
        return []
    (x0, y0), (x1, y1) = box
    out = []
    for shp in shapes[:limit]:
        a = np.asarray(shp, dtype=np.float64).reshape(-1, 2)
        if len(a) and ((a[:, 0] >= x0) & (a[:, 0] <= x1) & (a[:, 1] >= y0)
                       & (a[:, 1] <= y1)).any():
            out.append(a)
    return out


class RolloutAnimationCallback(Callback):
    """GIF of a short closed-loop rollout at validation.

    Args:
        every_n_validations: animate at every n-th validation epoch.
        rollout_steps: simulation steps animated (25 = 10 s).
        fps: frames per second of the GIF.
        seed: simulator seed.
        key: logger key / file prefix.
    """

    def __init__(self, every_n_validations: int = 5, rollout_steps: int = 25, fps: int = 5,
                 seed: int = 4321, key: str = "media/rollout"):
        self.every_n_validations = max(1, int(every_n_validations))
        self.rollout_steps = int(rollout_steps)
        self.fps = int(fps)
        self.seed = int(seed)
        self.key = key
        self.n_validations = 0
        self.paths: list[Path] = []

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module) -> None:
        if not validation_due(self, trainer):
            return
        self._animate(trainer, pl_module)

    @rank_zero_only
    def _animate(self, trainer: pl.Trainer, pl_module) -> None:
        dm = trainer.datamodule
        periods = list(getattr(dm, "val_periods", None) or [])
        if not periods:
            return
        period = periods[0]
        start = max(pl_module.scene_cfg.n_past - 1,
                    (period.n_total_steps - self.rollout_steps) // 2)
        n = min(self.rollout_steps, period.n_total_steps - start - 1)
        if n < 2:
            return
        surface = dm.surface
        roll = learner_rollout(pl_module, period, surface, start, n, self.seed)
        sim, rec = roll.pos, roll.recorded(period)
        pts = np.concatenate([sim.reshape(-1, 2), rec.reshape(-1, 2)])
        pts = pts[np.isfinite(pts).all(1)]
        box = (pts.min(0), pts.max(0)) if len(pts) else ((0, 0), (0, 0))
        base = Path(trainer.log_dir or trainer.default_root_dir) / "figures"
        path = base / f"{self.key.replace('/', '_')}_step{trainer.global_step:07d}.gif"
        write_rollout_gif(sim, rec, path, _lane_lines(surface, box), self.fps,
                          f"{pl_module.variant}, step {trainer.global_step}")
        self.paths.append(path)
        from lightning.pytorch.loggers import WandbLogger

        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                logger.log_video(key=self.key, videos=[str(path)], step=trainer.global_step,
                                 format=["gif"])
