"""IDM calibration of a prepared cache: :func:`calibrate_cache`.

Library code shared by ``lasil-pyg baseline sumo`` (:mod:`lasil_pyg.baselines.cli`, which
re-exports it), ``lasil-pyg evaluate`` and the demo.
"""

from __future__ import annotations

from pathlib import Path

from lasil_pyg.baselines.idm import IDMCalibration, calibrate


def calibrate_cache(cache, out: Path | None = None, iters: int = 600,
                    max_steps: int | None = None, log=print) -> IDMCalibration:
    """Fit IDM per vehicle type on ``cache``'s training periods.

    A cache without training periods falls back to its excluded periods, then (with a
    warning: the baseline then sees the test data) to its test periods.
    """
    split = next((s for s in ("train", "excluded", "test") if cache.period_ids(s)), None)
    if split is None:
        raise ValueError(f"{cache.root}: no periods to calibrate on")
    pids = cache.period_ids(split)
    if split != "train" and log:
        log(f"WARNING: {cache.root} has no training periods; calibrating IDM on its "
            f"{split} periods")
    cal = calibrate([cache.period(p) for p in pids], iters=iters, max_steps=max_steps)
    table = cal.table()
    if log:
        log(f"IDM calibration on {len(pids)} period(s):\n{table}")
        flagged = [(f.vtype, f.at_bound) for f in cal.fits if f.at_bound]
        if flagged:
            log("parameters that ended on a bound: "
                + "; ".join(f"{t}: {', '.join(b)}" for t, b in flagged))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        cal.save(out / "idm_calibration.json")
        (out / "idm_calibration.md").write_text(table + "\n")
    return cal
