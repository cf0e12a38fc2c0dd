"""End to end: ``lasil-pyg demo --quick`` (tiny synthetic preset, very few steps)."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path, capsys):
    from lasil_pyg.cli import main

    assert main(["demo", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "SYNTHETIC" in out
    res = json.loads((tmp_path / "results" / "results.json").read_text())
    assert res["synthetic"] is True
    names = set(res["results"])
    # the paper's row names
    assert {"BC", "LASIL", "SUMO", "w/o Augmentation"} <= names
    for name in ("BC", "LASIL", "SUMO"):
        for proto, key in (("short", "pos_rmse"), ("long", "density_rmse")):
            assert res["results"][name][proto][key]["mean"] is not None, (name, proto, key)
    figs = tmp_path / "results" / "figures"
    assert (figs / "density_speed_maps.png").is_file()
    assert (figs / "runtime_per_step.png").is_file()
    assert (tmp_path / "results" / "idm_calibration.md").is_file()
