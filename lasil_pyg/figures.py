"""Evaluation figures (PNG; logged to wandb when a run name is given).

- :func:`edge_maps`: per-edge mean density and speed for the record and every method
  (the paper's density/speed figure), edges drawn as their centre lines;
- :func:`distributions`: speed and leader-gap histograms, simulated vs recorded;
- :func:`runtime_per_step`: wall time per simulation step vs number of agents;
- :func:`trajectories`: a few vehicles, simulated vs recorded;
- :func:`change_maps`: the what-if change in mean density and speed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_edges(ax, net, values: np.ndarray, cmap: str, vmin=None, vmax=None, label=""):
    from matplotlib.collections import LineCollection

    segs = [np.asarray(s) for s in net.edge_shape]
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v)
    ax.add_collection(LineCollection([s for s, o in zip(segs, ~ok) if o], colors="0.85",
                                     linewidths=1.0))
    lc = LineCollection([s for s, o in zip(segs, ok) if o], cmap=cmap, linewidths=2.0)
    lc.set_array(v[ok])
    if vmin is not None:
        lc.set_clim(vmin, vmax)
    ax.add_collection(lc)
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    return lc


def edge_maps(rec_maps: dict, method_maps: dict[str, dict], net, path: Path) -> Path:
    """Rows density (veh/km) / speed (m/s); columns record, then each method."""
    plt = _plt()
    cols = [("recorded", rec_maps)] + list(method_maps.items())
    fig, axes = plt.subplots(2, len(cols), figsize=(3.6 * len(cols) + 1.5, 7.0),
                             squeeze=False, layout="constrained")
    for row, (key, unit, cmap) in enumerate((("density", "veh/km", "magma_r"),
                                             ("speed", "m/s", "viridis"))):
        vals = [np.asarray(m[key], dtype=np.float64) for _, m in cols]
        allv = np.concatenate([v[np.isfinite(v)] for v in vals] + [np.zeros(1)])
        vmax = float(np.percentile(allv, 98)) or 1.0
        for c, (name, _) in enumerate(cols):
            lc = _draw_edges(axes[row, c], net, vals[c], cmap, 0.0, vmax)
            axes[row, c].set_title(f"{name}\nmean {key}", fontsize=9)
        fig.colorbar(lc, ax=axes[row].tolist(), label=f"{key} ({unit})", shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def change_maps(delta_density: np.ndarray, delta_speed: np.ndarray, net, path: Path,
                title: str = "") -> Path:
    """What-if maps: change (modified - original) of mean density and speed per edge."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    for ax, v, name, unit in ((axes[0], delta_density, "density", "veh/km"),
                              (axes[1], delta_speed, "speed", "m/s")):
        v = np.asarray(v, dtype=np.float64)
        lim = float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else 1.0
        lc = _draw_edges(ax, net, v, "coolwarm", -lim or -1.0, lim or 1.0)
        ax.set_title(f"change of mean {name}")
        fig.colorbar(lc, ax=ax, label=f"Δ {name} ({unit})", shrink=0.8)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def distributions(samples: dict[str, dict], path: Path) -> Path:
    """Speed and leader-gap histograms; ``samples[method]`` has speed/gap/rec_speed/rec_gap."""
    from lasil_pyg.metrics import DEFAULT_BINS

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    first = next(iter(samples.values()), {})
    for ax, key, unit in ((axes[0], "speed", "m/s"), (axes[1], "gap", "m")):
        bins = DEFAULT_BINS[key]
        rec = np.asarray(first.get(f"rec_{key}", []), dtype=np.float64)
        rec = rec[np.isfinite(rec)]
        if rec.size:
            ax.hist(rec, bins, density=True, color="0.6", label="recorded")
        for name, s in samples.items():
            x = np.asarray(s.get(key, []), dtype=np.float64)
            x = x[np.isfinite(x)]
            if x.size:
                ax.hist(x, bins, density=True, histtype="step", lw=1.5, label=name)
        ax.set_xlabel(f"{key} ({unit})")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def runtime_per_step(runtime: dict[str, list], path: Path) -> Path:
    """Scatter of (mean active agents, wall seconds per step) of every rollout, per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, pts in runtime.items():
        if pts:
            a = np.asarray(pts, dtype=np.float64)
            ax.scatter(a[:, 0], a[:, 1] * 1000, s=12, label=name)
    ax.set_xlabel("agents (mean active)")
    ax.set_ylabel("wall time per step (ms)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectories(examples: dict[str, dict], net, path: Path, n_vehicles: int = 5,
                 seed: int = 0) -> Path:
    """A few vehicles' simulated (solid) and recorded (dashed) paths, one panel per method."""
    plt = _plt()
    fig, axes = plt.subplots(1, max(1, len(examples)), figsize=(5 * max(1, len(examples)), 5),
                             squeeze=False)
    rng = np.random.default_rng(seed)
    for ax, (name, ex) in zip(axes[0], examples.items()):
        sim, rec = ex["sim"], ex["rec"]
        longest = np.argsort(-np.isfinite(rec[..., 0]).sum(0))[:max(20, n_vehicles)]
        pick = rng.choice(longest, min(n_vehicles, len(longest)), replace=False)
        _draw_edges(ax, net, np.full(net.n_edges, np.nan), "viridis")
        for k, v in enumerate(pick):
            c = f"C{k}"
            ax.plot(rec[:, v, 0], rec[:, v, 1], "--", color=c, lw=1)
            ax.plot(sim[:, v, 0], sim[:, v, 1], "-", color=c, lw=1.5)
        ax.set_title(f"{name} (solid) vs recorded (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def log_to_wandb(paths: list[Path], run_name: str) -> None:
    """Log PNGs as images to a wandb run of that name (offline unless configured)."""
    import wandb

    run = wandb.init(name=run_name, project="lasil-pyg", job_type="evaluate", reinit=True)
    run.log({p.stem: wandb.Image(str(p)) for p in paths})
    run.finish()


def write_all(details: dict, net, out: Path, wandb_run: str | None = None) -> list[Path]:
    """All evaluation figures from :func:`lasil_pyg.evaluate.evaluate_methods` details
    (first seed of every method)."""
    out = Path(out) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    first = {name: rs[0] for name, rs in details.items() if rs}
    paths = []
    with_maps = {n: r for n, r in first.items() if r.maps}
    if with_maps:
        rec = next(iter(with_maps.values())).rec_maps
        paths.append(edge_maps(rec, {n: r.maps for n, r in with_maps.items()}, net,
                               out / "density_speed_maps.png"))
        paths.append(distributions({n: r.samples for n, r in with_maps.items()},
                                   out / "distributions.png"))
        paths.append(trajectories({n: r.example for n, r in with_maps.items() if r.example},
                                  net, out / "trajectories.png"))
    paths.append(runtime_per_step({n: [p for r in rs for p in r.runtime]
                                   for n, rs in details.items()}, out / "runtime_per_step.png"))
    if wandb_run:
        log_to_wandb(paths, wandb_run)
    return paths
