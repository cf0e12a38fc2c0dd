"""``lasil-pyg demo``: the synthetic town end to end, on a CPU, in about 20 minutes.

Steps (progress printed as it goes): generate the synthetic town dataset with SUMO
(``lasil_pyg.synth.generate``), prepare it (``lasil_pyg.data.prepare.prepare``), train BC and
LASIL with the CPU-sized configs (``configs/demo_bc.yaml``, ``configs/demo_lasil.yaml``),
evaluate both plus the calibrated SUMO baseline and, while the time budget allows, the
simulator ablations of the LASIL checkpoint (no projection, no LQR), print the tables and
write the figures. ``--quick`` runs the same pipeline on the ``tiny`` preset with very few
training steps and protocol sizes (a smoke test, not a result).

The data is synthetic: SUMO-generated traffic in pNEUMA's format, not real drone data; the
tables say so.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from lasil_pyg import validation as V

SYNTHETIC_NOTE = ("NOTE: all data in this demo is SYNTHETIC (SUMO-generated traffic written in "
                  "pNEUMA's raw format), not real pNEUMA drone recordings.")


def _config(name: str) -> Path:
    import lasil_pyg.configs as configs

    path = Path(configs.__file__).parent / name
    if not path.is_file():
        raise FileNotFoundError(f"{path}: packaged config missing")
    return path


def _find_net(root: Path) -> Path:
    for pattern in ("network.net.xml", "network.net.xml.gz", "*.net.xml", "*.net.xml.gz"):
        hits = sorted(root.rglob(pattern))
        if hits:
            return hits[0]
    raise FileNotFoundError(f"{root}: the synthetic dataset has no SUMO network")


def _raw_dir(root: Path) -> Path:
    if (root / "raw").is_dir():
        return root / "raw"
    if any(root.glob("*.csv")):
        return root
    hits = sorted({p.parent for p in root.rglob("*.csv")})
    if not hits:
        raise FileNotFoundError(f"{root}: the synthetic dataset has no raw CSV files")
    return hits[0]


def train(config: str, cache_dir: Path, run_root: Path, name: str, max_steps: int | None,
          extra: list[str] | None = None) -> Path:
    """Fit one config through :func:`lasil_pyg.train_cli.main`; returns the checkpoint.

    The run folder ``run_root/name`` belongs to the demo (benchmark): a re-run starts that
    run over (``--overwrite_run true``), so the returned checkpoint is never an older one.
    """
    from lasil_pyg.train_cli import main as fit_main

    argv = ["fit", "--config", str(_config(config)), "--data.cache_dir", str(cache_dir),
            "--run_root", str(run_root), "--run_name", name, "--trainer.logger", "CSVLogger",
            "--overwrite_run", "true"]
    if max_steps is not None:
        argv += ["--trainer.max_steps", str(max_steps)]
    argv += list(extra or [])
    code = fit_main(argv)
    if code:
        raise RuntimeError(f"training {config} failed with exit status {code}")
    ckdir = run_root / name / "checkpoints"
    last = ckdir / "last.ckpt"
    if last.is_file():
        return last
    hits = sorted(ckdir.glob("*.ckpt"))
    if not hits:
        raise FileNotFoundError(f"{ckdir}: training wrote no checkpoint")
    return hits[-1]


class _Clock:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0

    def log(self, msg: str) -> None:
        m, s = divmod(int(self()), 60)
        print(f"[demo {m:02d}:{s:02d}] {msg}", flush=True)


def run_demo(out: Path, quick: bool = False, seed: int = 0, budget_min: float = 20.0,
             ablations: bool = True, threads: int | None = 1) -> dict:
    """The whole demo; returns ``{"results": ..., "tables": str, "figures": [...]}``.

    ``threads``: torch intra-op threads (1 by default: the demo's graphs have tens of
    nodes, where more threads only add synchronisation; on a loaded 2-core machine one
    thread was ~10x faster per simulator step than two). None keeps torch's default.
    """
    import torch

    if threads:
        torch.set_num_threads(int(threads))
    from lasil_pyg import synth
    from lasil_pyg.baselines.calibration import calibrate_cache
    from lasil_pyg.data.cache import Cache
    from lasil_pyg.data.prepare import prepare
    from lasil_pyg.evaluate import (
        EvalConfig,
        evaluate_methods,
        learned_method,
        paper_methods,
        sumo_method,
        write_results,
    )
    from lasil_pyg.figures import write_all
    from lasil_pyg.roads.network import RoadNetwork

    clock = _Clock()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    print(SYNTHETIC_NOTE, flush=True)
    preset = "tiny" if quick else "town"
    clock.log(f"1/5 generating the synthetic '{preset}' dataset with SUMO")
    # out/data/<preset> is the demo's own folder: a re-run regenerates it (byte-identical
    # for the same seed, so `prepare` below resumes from the cache instead of redoing it)
    data_root = Path(synth.generate(preset=preset, out=out / "data" / preset, seed=seed,
                                    overwrite=True))
    raw, net_path = _raw_dir(data_root), _find_net(data_root)
    clock.log(f"2/5 preparing the cache from {raw}")
    cache_dir = out / "cache" / preset
    # the demo's own cache: periods of an earlier run with other data (another --seed) are
    # redone instead of refused; identical ones are reused
    prepare(raw, net_path, cache_dir, workers=1, lights_from_net=True, overwrite=True)
    cache = Cache(cache_dir)
    net = RoadNetwork.load(cache.network_path)
    steps = 20 if quick else None  # None: the configs' CPU-sized step counts
    quick_args = ["--trainer.val_check_interval", "10", "--trainer.limit_val_batches", "1"] \
        if quick else []
    ckpts = {}
    for name, config in (("BC", "demo_bc.yaml"), ("LASIL", "demo_lasil.yaml")):
        clock.log(f"3/5 training {name} ({config})")
        ckpts[name] = train(config, cache_dir, out / "runs", f"demo_{name.lower()}", steps,
                            quick_args)
        clock.log(f"    {name} checkpoint: {ckpts[name]}")
    clock.log("4/5 calibrating the SUMO baseline (IDM per vehicle type)")
    cal = calibrate_cache(cache, out / "results", max_steps=300 if quick else None)
    cfg = (EvalConfig(n_scenes=1, n_rollouts=2, short_s=8.0, long_s=20.0) if quick
           else EvalConfig(n_scenes=8, n_rollouts=5, long_s=800.0))
    # the paper's rows (evaluate.PAPER_ROWS) that two trainings give: BC and w/o Augmentation
    # are the BC policy without / with projection and LQR; the LASIL ablations are simulator
    # switches on the LASIL checkpoint, run while the time budget lasts
    methods = {"SUMO": sumo_method(net, cache.network_path, cal)}
    methods.update(paper_methods(net, bc=ckpts["BC"], lasil=ckpts["LASIL"], ablations=False))
    clock.log(f"5/5 evaluating {', '.join(methods)} (short term: {cfg.n_scenes} scenes x "
              f"{cfg.n_rollouts} rollouts; long term: {cfg.long_s:.0f} s per test period)")
    results, details = evaluate_methods(cache, methods, net, "all", [seed], cfg,
                                        log=clock.log)
    budget = budget_min * 60
    per_method = clock() / max(1, len(methods) + 3)  # rough: training counted as 3 methods
    if ablations:
        for label, kw in (("w/o On-road Projection", {"project": False}),
                          ("w/o LQR", {"lqr": False})):
            if clock() + per_method > budget and not quick:
                clock.log(f"    skipping ablation {label}: time budget of {budget_min:.0f} min")
                continue
            clock.log(f"    ablation {label}")
            r, d = evaluate_methods(cache, {label: learned_method(ckpts["LASIL"], net, **kw)},
                                    net, "all", [seed], cfg, log=clock.log)
            results.update(r)
            details.update(d)
    table = write_results(results, out / "results", "Demo: synthetic town", synthetic=True,
                          cfg=cfg)
    figs = write_all(details, net, out / "results")
    print("\n" + SYNTHETIC_NOTE + "\n")
    print((out / "results" / "idm_calibration.md").read_text())
    print(table, flush=True)
    clock.log(f"done: tables in {out / 'results'}, figures in {out / 'results' / 'figures'}")
    return {"results": results, "tables": table, "figures": figs, "seconds": clock()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", help="output directory")
    parser.add_argument("--quick", action="store_true",
                        help="tiny preset, very few steps (smoke test, minutes)")
    parser.add_argument("--seed", type=V.seed, default=0)
    parser.add_argument("--budget-min", type=V.positive_float, default=20.0,
                        help="skip the ablations when they would exceed this budget")
    parser.add_argument("--no-ablations", action="store_true")
    parser.add_argument("--threads", type=V.non_negative_int, default=1,
                        help="torch threads (0: torch's default)")


def run(args: argparse.Namespace) -> int:
    run_demo(Path(args.out), quick=args.quick, seed=args.seed, budget_min=args.budget_min,
             ablations=not args.no_ablations, threads=args.threads or None)
    return 0
