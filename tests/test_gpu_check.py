"""benchmarks/gpu_check.py runs on CPU (its quick mode) and reports sane figures.

The check is meant for a CUDA machine; here it only has to work device-agnostically, so the
tests never assume CUDA.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("gpu_check", ROOT / "benchmarks" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_straight_period_is_valid_and_all_present():
    gc = _load()
    period, surface = gc.straight_period(40, n_total=15)
    assert period.n_vehicles == 40 and (period.first_step == 0).all()
    assert (period.n_steps == 15).all()
    # recorded points lie on their own route, in order, and inside the road band
    pos = period.pos.reshape(40, 15, 2)
    assert np.allclose(np.diff(pos[:, :, 0], axis=1), 8.0 * 0.4, atol=1e-4)
    route = period.route_xy[period.route_offset[:-1] + period.prog.reshape(40, 15)[:, 3]]
    assert np.allclose(route[:, 1], pos[:, 3, 1]) and (route[:, 0] <= pos[:, 3, 0] + 1e-3).all()
    assert np.allclose(surface.distance_to_road(period.pos), 0.0)


def test_sim_check_small_on_cpu():
    gc = _load()
    r = gc.sim_check(30, hidden=32, steps=2, warmup=1, device=torch.device("cpu"))
    assert r["n"] == 30 and r["mean_active"] == pytest.approx(30)
    assert r["ms_per_step"] > 0 and r["agent_steps_per_s"] > 0 and r["peak_mb"] is None
    assert set(r["stage_ms"]) >= {"policy", "projection", "lqr"}


@pytest.mark.slow
def test_quick_cpu_mode_end_to_end(tmp_path, capsys):
    gc = _load()
    out = gc.main(["--device", "cpu", "--quick", "--json", str(tmp_path / "g.json")])
    text = capsys.readouterr().out
    assert "simulator" in text and "training step" in text and "short fit" in text
    assert [r["n"] for r in out["sim"]] == [100, 300]
    assert all(r["agent_steps_per_s"] > 0 and r["nan_guard"] == 0 for r in out["sim"])
    assert out["train"]["steps"] >= 1 and out["train"]["s_per_step"] > 0
    assert out["fit"]["finite"] and math.isfinite(out["fit"]["last_loss"])
    assert (tmp_path / "g.json").exists()


def test_device_launcher_parses_and_refuses_an_unknown_step():
    """benchmarks/gpu_check_device.sh (fetch here, run on the lent machine) is valid bash and
    answers a missing or unknown step with its usage and exit status 2."""
    import subprocess

    script = ROOT / "benchmarks" / "gpu_check_device.sh"
    subprocess.run(["bash", "-n", str(script)], check=True)
    for args in ([], ["install"]):
        proc = subprocess.run(["bash", str(script), *args], capture_output=True, text=True)
        assert proc.returncode == 2 and "usage" in proc.stderr
