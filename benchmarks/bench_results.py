"""The results benchmark: the paper's rows on a synthetic 15-minute benchmark, several seeds.

Per seed: train BC (variant ``bc``) and LASIL (and, with ``--naive-vae``, the naive VAE) from
the CPU-sized demo configs with ``seed_everything = seed``; evaluate the paper's rows
(:data:`lasil_pyg.evaluate.PAPER_ROWS`: SUMO, BC, LASIL, w/o Augmentation, [w/o
Context-conditioned], w/o On-road Projection, w/o LQR) with the paper's short- and long-term
protocols on the test day (evaluation seed = training seed), and the SUMO baseline (IDM
calibrated once on the training periods). Trainings of different seeds run in parallel
processes (``--jobs``), each on one thread.

Prints and writes (``OUT/results``): the table (mean ± std over seeds; the data is
SYNTHETIC), one verdict line per claim of issue 10 (a claim holds when it holds in a
majority of seeds), ``learning_curves.png`` (validation NLL and closed-loop validation
position RMSE against training steps, LASIL vs w/o Augmentation, from the runs' logs) and
``bench_meta.json`` (settings, budget and wall time).

Usage (the README's run)::

    lasil-pyg synth --preset bench --out data/bench
    lasil-pyg prepare --raw data/bench/raw --net data/bench/network.net.xml \\
        --out data/bench_cache --lights-from-net
    python benchmarks/bench_results.py --cache data/bench_cache --out bench_out \\
        --seeds 3 --max-steps 3000 --batch-size 2 --scenes 16 --rollouts 5 --jobs 2
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CLAIMS = [
    ("LASIL", "BC", "long", "density_rmse", "long-term density RMSE"),
    ("LASIL", "w/o Augmentation", "long", "density_rmse", "long-term density RMSE"),
    ("LASIL", "BC", "long", "offroad", "long-term off-road rate"),
    ("LASIL", "w/o Augmentation", "long", "offroad", "long-term off-road rate"),
    ("LASIL", "SUMO", "short", "pos_rmse", "short-term position RMSE"),
]
TRAININGS = {"bc": ("demo_bc.yaml",), "lasil": ("demo_lasil.yaml",),
             "naive_vae": ("demo_no_context.yaml",),
             # the RL baselines: the paper-sized config + the CPU-sized overlay
             "marl": ("marl.yaml", "demo_rl.yaml"), "marl_bc": ("marl_bc.yaml", "demo_rl.yaml"),
             "ps_gail": ("ps_gail.yaml", "demo_rl.yaml"), "rail": ("rail.yaml", "demo_rl.yaml")}
RL_KINDS = ("marl", "marl_bc", "ps_gail", "rail")
RL_CLAIMS = [("LASIL", row, proto, key, label)
             for row in ("MARL", "MARL+BC", "PS-GAIL", "RAIL")
             for proto, key, label in (("short", "pos_rmse", "short-term position RMSE"),
                                       ("long", "density_rmse", "long-term density RMSE"),
                                       ("long", "offroad", "long-term off-road rate"))]


def verdicts(results: dict) -> list[str]:
    """One line per claim: means, per-seed wins, PASS when the claim holds in a majority."""
    lines = []
    claims = CLAIMS + [c for c in RL_CLAIMS if c[1] in results]
    for a, b, proto, key, label in claims:
        va = np.asarray(results.get(a, {}).get(proto, {}).get(key, []), dtype=np.float64)
        vb = np.asarray(results.get(b, {}).get(proto, {}).get(key, []), dtype=np.float64)
        if va.size == 0 or vb.size == 0:
            lines.append(f"[n/a ] {a} vs {b} on {label}: missing results")
            continue
        n = min(len(va), len(vb))
        wins = int((va[:n] < vb[:n]).sum())
        ma, mb = float(np.nanmean(va)), float(np.nanmean(vb))
        tag = "PASS" if wins * 2 > n else "FAIL"
        lines.append(f"[{tag}] {a} < {b} on {label}: {ma:.4g} vs {mb:.4g} (lower is better; "
                     f"{a} wins {wins}/{n} seeds; std {np.nanstd(va):.3g} / {np.nanstd(vb):.3g})")
    return lines


def _train_one(kind: str, seed: int, cache: Path, runs: Path, steps: int, batch: int,
               val_every: int, budget_min: float | None = None) -> Path:
    """One training in a subprocess (one thread), through `lasil-pyg fit`; returns last.ckpt.

    A run that already reached ``steps`` is reused; a run that stopped earlier (killed, or
    finished with fewer ``--max-steps`` in an earlier call) is resumed from its last.ckpt to
    ``steps`` (same optimiser state, learner buffer and logs), which is how the learning
    curves extend from one budget to a longer one. With ``budget_min`` every training gets
    the same wall-clock budget (Lightning's ``max_time``; ``steps`` stays the cap) and the
    step it reached is recorded."""
    name = f"{kind}_seed{seed}"
    done = runs / name / "DONE"
    last = _newest_last(runs / name / "checkpoints")
    if last is not None and (_done_steps(done) >= steps or (budget_min and done.is_file())):
        return last
    from lasil_pyg.demo import _config

    configs = [a for c in TRAININGS[kind] for a in ("--config", str(_config(c)))]
    cmd = [sys.executable, "-m", "lasil_pyg.cli", "fit", *configs,
           "--data.cache_dir", str(cache), "--run_root", str(runs), "--run_name", name,
           "--trainer.logger", "CSVLogger", "--seed_everything", str(seed),
           "--trainer.max_steps", str(steps),
           "--data.batch_size", str(batch), "--trainer.val_check_interval", str(val_every),
           "--trainer.enable_progress_bar", "false", "--overwrite_run", "true"]
    if budget_min:
        cmd += ["--trainer.max_time", _max_time(budget_min)]
    if last is not None:  # an interrupted or shorter run: resume it
        cmd = [c for c in cmd if c not in ("--overwrite_run", "true")] + ["--ckpt_path",
                                                                          str(last)]
    log = (runs / f"{name}.log").open("a")
    env = dict(__import__("os").environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    last = _newest_last(runs / name / "checkpoints")
    if code or last is None:
        raise RuntimeError(f"training {name} failed (exit {code}); see {runs / name}.log")

    reached = checkpoint_step(last)
    if budget_min:
        done.write_text(f"{reached} steps in a {budget_min:g}-minute budget\n")
        return last
    if reached < steps - val_every:
        raise RuntimeError(f"training {name}: its last checkpoint {last} is at step {reached}, "
                           f"not {steps}")
    if reached < steps:
        # Checkpoints are written at validations; after a resume the validation points are
        # counted from the resumed batch, so the last one can fall up to `val_every` steps
        # before the end. The step evaluated is recorded in bench_meta.json.
        print(f"[bench] {name}: last checkpoint at step {reached} (budget {steps})", flush=True)
    done.write_text(f"{steps} steps\n")
    return last


def _max_time(minutes: float) -> str:
    """Lightning's ``DD:HH:MM:SS`` for a budget in minutes (whole seconds)."""
    s = int(round(minutes * 60))
    return f"00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def checkpoint_step(path: Path) -> int:
    """The optimiser step a checkpoint was written at (loaded with ``weights_only``)."""
    import torch

    return int(torch.load(path, map_location="cpu", weights_only=True)["global_step"])


def _newest_last(ckdir: Path) -> Path | None:
    """The most recent ``last*.ckpt`` of a run (Lightning versions the name, ``last-v1``,
    when a resumed run finds a ``last.ckpt`` it did not write itself)."""
    hits = sorted(ckdir.glob("last*.ckpt"), key=lambda p: p.stat().st_mtime)
    return hits[-1] if hits else None


def _done_steps(done: Path) -> int:
    """Steps a finished run reached (its DONE file; 0 when unfinished or unreadable)."""
    try:
        return int(done.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


def _curves(runs: Path, kind: str, seeds: list[int], key: str) -> dict[int, list[float]]:
    """``{step: [value per seed]}`` of a logged metric from the runs' CSV logs."""
    out: dict[int, list[float]] = {}
    for seed in seeds:
        for f in sorted((runs / f"{kind}_seed{seed}").rglob("metrics.csv")):
            for row in csv.DictReader(f.open()):
                if row.get(key):
                    out.setdefault(int(row["step"]), []).append(float(row[key]))
    return dict(sorted(out.items()))


def _save(fig, title: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curves(runs: Path, seeds: list[int], path: Path) -> dict:
    """Learning curves of LASIL vs w/o Augmentation (the ``bc`` runs validate with
    projection and LQR); returns the plotted numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("val/policy_nll", "validation NLL (expert, perturbed frames)"),
            ("val_closed/pos_rmse", "closed-loop validation pos. RMSE (m), 10 s"),
            ("diag/vae_err_m_t-3.6s", "LASIL VAE reconstruction error at -3.6 s (m)")]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6))
    data: dict = {}
    for ax, (key, title) in zip(axes, keys):
        for kind, label in (("lasil", "LASIL"), ("bc", "w/o Augmentation")):
            c = _curves(runs, kind, seeds, key)
            if not c:
                continue
            steps = np.array(list(c))
            if key.startswith("diag/"):  # training-step diagnostics: bin them
                bins = np.linspace(0, steps.max() + 1, 21)
                vals = [np.mean([v for s, vs in c.items() if lo <= s < hi for v in vs])
                        for lo, hi in zip(bins[:-1], bins[1:])]
                steps, mean, sd = (bins[:-1] + bins[1:]) / 2, np.array(vals), None
            else:
                mean = np.array([np.mean(v) for v in c.values()])
                sd = np.array([np.std(v) for v in c.values()])
            ax.plot(steps, mean, "-o", ms=3, label=label)
            if sd is not None:
                ax.fill_between(steps, mean - sd, mean + sd, alpha=0.2)
            data[f"{label}:{key}"] = {"steps": steps.tolist(), "mean": np.asarray(mean).tolist()}
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("training step")
        ax.legend(fontsize=8)
    _save(fig, "SYNTHETIC bench preset; mean ± std over seeds", path)
    return data


def plot_rl_curves(runs: Path, seeds: list[int], kinds: list[str], path: Path) -> dict:
    """The RL baselines' training curves: episode return, off-road share and episode length
    of the collections, and the validation NLL, against training steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("rollout/return", "mean episode return per vehicle"),
            ("rollout/offroad_share", "off-road share of transitions"),
            ("rollout/episode_length", "acting steps per vehicle (of 50)"),
            ("val/policy_nll", "validation NLL (expert)")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.4 * len(keys), 3.4))
    data: dict = {}
    for ax, (key, title) in zip(axes, keys):
        for kind in kinds:
            c = _curves(runs, kind, seeds, key)
            if not c:
                continue
            steps = np.array(list(c))
            mean = np.array([np.mean(v) for v in c.values()])
            ax.plot(steps, mean, "-", lw=1.2, label=kind)
            data[f"{kind}:{key}"] = {"steps": steps.tolist(), "mean": mean.tolist()}
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("training step")
        ax.legend(fontsize=7)
    _save(fig, "RL baselines, SYNTHETIC bench preset; mean over seeds", path)
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="prepared cache (e.g. of `synth --preset "
                    "bench`)")
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=3000, help="training steps per model")
    ap.add_argument("--batch-size", type=int, default=2, help="whole scenes per batch")
    ap.add_argument("--val-every", type=int, default=250, help="validation interval (steps)")
    ap.add_argument("--naive-vae", action="store_true", help="also train w/o Context-cond.")
    ap.add_argument("--rl", action="store_true",
                    help="also train the RL baselines (MARL, MARL+BC, PS-GAIL, RAIL)")
    ap.add_argument("--budget-minutes", type=float, default=None,
                    help="equal wall-clock budget per training (minutes, one thread); "
                         "--max-steps stays the cap")
    ap.add_argument("--scenes", type=int, default=16)
    ap.add_argument("--rollouts", type=int, default=5)
    ap.add_argument("--long-seconds", type=float, default=800.0)
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes")
    ap.add_argument("--no-ablations", action="store_true",
                    help="skip the w/o On-road Projection / w/o LQR rows")
    ap.add_argument("--sumo-from", default=None,
                    help="an earlier run's OUT/eval folder: reuse its SUMO rows (SUMO does not "
                         "depend on the training budget; same seeds, same protocol)")
    ap.add_argument("--runs", default=None,
                    help="training runs folder (default OUT/runs); runs there that stopped "
                         "at fewer steps are resumed to --max-steps")
    args = ap.parse_args(argv)
    for name in ("seeds", "max_steps", "batch_size", "val_every", "scenes", "rollouts", "jobs"):
        if getattr(args, name) < 1:
            raise SystemExit(f"bench_results: --{name.replace('_', '-')} must be >= 1")
    t0 = time.perf_counter()
    out, cache_dir = Path(args.out), Path(args.cache)
    runs = Path(args.runs) if args.runs else out / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seeds))
    kinds = (["lasil", "bc"] + (["naive_vae"] if args.naive_vae else [])
             + (list(RL_KINDS) if args.rl else []))
    print("NOTE: SYNTHETIC data (SUMO-generated), not real pNEUMA recordings.", flush=True)

    # 1. trainings, `jobs` at a time
    from concurrent.futures import ThreadPoolExecutor

    jobs = [(k, s) for s in seeds for k in kinds]
    with ThreadPoolExecutor(args.jobs) as pool:
        futs = {(k, s): pool.submit(_train_one, k, s, cache_dir, runs, args.max_steps,
                                    args.batch_size, args.val_every, args.budget_minutes)
                for k, s in jobs}
        ckpts = {key: f.result() for key, f in futs.items()}
    t_train = time.perf_counter() - t0
    print(f"[bench {t_train:.0f}s] trainings done", flush=True)

    # 2. evaluation of every seed in its own process (`_eval_seed`), `jobs` at a time
    def run_eval(seed: int) -> dict:
        dst = out / "eval" / f"seed{seed}"
        cmd = [sys.executable, __file__, "--_eval-seed", str(seed), "--cache", str(cache_dir),
               "--out", str(dst), "--scenes", str(args.scenes), "--rollouts",
               str(args.rollouts), "--long-seconds", str(args.long_seconds)]
        for k in kinds:
            cmd += [f"--{k.replace('_', '-')}-ckpt", str(ckpts[(k, seed)])]
        if args.no_ablations:
            cmd += ["--no-ablations"]
        if args.sumo_from:
            cmd += ["--sumo-from", str(Path(args.sumo_from) / f"seed{seed}")]
        env = dict(__import__("os").environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        with (out / "eval" / f"seed{seed}.log").open("w") as log:
            code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        if code:
            raise RuntimeError(f"evaluation of seed {seed} failed; see {out}/eval/seed{seed}.log")
        return json.loads((dst / "raw_results.json").read_text())

    (out / "eval").mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(args.jobs) as pool:
        per_seed = list(pool.map(run_eval, seeds))
    results: dict = {}
    for r in per_seed:
        for name, d in r.items():
            dst = results.setdefault(name, {"short": {}, "long": {}})
            for proto, metrics in d.items():
                for k, v in metrics.items():
                    dst[proto].setdefault(k, []).extend(v)
    from lasil_pyg.evaluate import PAPER_ROWS, EvalConfig, write_results

    order = [r for r in PAPER_ROWS if r in results] + [r for r in results if r not in PAPER_ROWS]
    results = {r: results[r] for r in order}
    cfg = EvalConfig(n_scenes=args.scenes, n_rollouts=args.rollouts, long_s=args.long_seconds)
    budget = (f"{args.budget_minutes:g} min per training (one thread)" if args.budget_minutes
              else f"{args.max_steps} steps")
    table = write_results(results, out / "results", f"Benchmark: {args.seeds} seeds, "
                          f"{budget}, bench preset (SYNTHETIC)", True, cfg)
    lines = verdicts(results)
    (out / "results" / "verdicts.txt").write_text("\n".join(lines) + "\n")
    curves = plot_curves(runs, seeds, out / "results" / "learning_curves.png")
    if any(k in kinds for k in RL_KINDS):
        curves.update(plot_rl_curves(runs, seeds, [k for k in kinds if k in RL_KINDS],
                                     out / "results" / "rl_curves.png"))
    (out / "results" / "learning_curves.json").write_text(json.dumps(curves, indent=1))
    wall = time.perf_counter() - t0
    (out / "results" / "bench_meta.json").write_text(json.dumps(
        {**{k: v for k, v in vars(args).items()}, "trainings": kinds,
         "checkpoint_steps": {f"{k}_seed{s}": checkpoint_step(p) for (k, s), p in ckpts.items()},
         "train_wall_s": t_train, "wall_s": wall, "machine": "2-core CPU, one thread per job"},
        indent=1))
    print(table)
    print("\n".join(lines))
    print(f"wall time {wall:.0f} s (trainings {t_train:.0f} s)")
    return 0


def eval_seed(argv: list[str]) -> int:
    """Evaluate one seed's checkpoints (a subprocess of :func:`main`)."""
    import torch

    torch.set_num_threads(1)
    ap = argparse.ArgumentParser()
    ap.add_argument("--_eval-seed", type=int, dest="seed", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", type=int, required=True)
    ap.add_argument("--rollouts", type=int, required=True)
    ap.add_argument("--long-seconds", type=float, required=True)
    for k in TRAININGS:
        ap.add_argument(f"--{k.replace('_', '-')}-ckpt", default=None)
    ap.add_argument("--no-ablations", action="store_true")
    ap.add_argument("--sumo-from", default=None)
    a = ap.parse_args(argv)
    from lasil_pyg.baselines.cli import calibrate_cache
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.evaluate import (
        EvalConfig,
        evaluate_methods,
        paper_methods,
        sumo_method,
        write_results,
    )
    from lasil_pyg.roads.network import RoadNetwork

    out = Path(a.out)
    cache = Cache(a.cache)
    net = RoadNetwork.load(cache.network_path)
    methods = {}
    reused = {}
    if a.sumo_from and (Path(a.sumo_from) / "raw_results.json").is_file():
        reused = {"SUMO": json.loads((Path(a.sumo_from) / "raw_results.json").read_text())
                  ["SUMO"]}
    else:
        cal = calibrate_cache(cache, out)
        methods["SUMO"] = sumo_method(net, cache.network_path, cal)
    rl = {k: getattr(a, f"{k}_ckpt") for k in RL_KINDS if getattr(a, f"{k}_ckpt")}
    methods.update(paper_methods(net, a.bc_ckpt, a.lasil_ckpt, a.naive_vae_ckpt,
                                 ablations=not a.no_ablations, rl=rl))
    cfg = EvalConfig(n_scenes=a.scenes, n_rollouts=a.rollouts, long_s=a.long_seconds)
    results, _ = evaluate_methods(cache, methods, net, "all", [a.seed], cfg)
    results = {**reused, **results}
    write_results(results, out, f"seed {a.seed} (SYNTHETIC)", True, cfg)
    (out / "raw_results.json").write_text(json.dumps(results))
    return 0


if __name__ == "__main__":
    if "--_eval-seed" in sys.argv:
        raise SystemExit(eval_seed(sys.argv[1:]))
    raise SystemExit(main())
