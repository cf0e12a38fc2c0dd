"""The wheel installs ``models``/``datamodules``/``callbacks``/``configs`` under ``lasil_pyg``.

Builds a wheel of the checkout and installs it with ``--no-deps`` into a fresh venv that
cannot see the editable install (no system site packages), then checks with ``find_spec``
(nothing is imported: torch is not there) and by listing the wheel and site-packages.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, **kw):
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    assert res.returncode == 0, f"{cmd} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
          "-w", d, ROOT], cwd=d)
    wheels = list(d.glob("lasil_pyg-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_contents(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert "lasil_pyg" in tops
    assert not tops & {"models", "datamodules", "callbacks", "configs", "tests", "benchmarks"}
    # every sub-package of the source tree is in the wheel (a new folder missing from
    # setup.cfg's `packages` would install without it)
    subs = {p.parent.name for p in (ROOT / "lasil_pyg").glob("*/__init__.py")}
    assert {"data", "roads", "synth", "scene", "sim", "rl", "baselines"} <= subs
    for sub in sorted(subs | {"models", "datamodules", "callbacks", "configs"}):
        assert f"lasil_pyg/{sub}/__init__.py" in names, sub
    yamls = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))
    if yamls:
        for y in yamls:
            assert f"lasil_pyg/configs/{y}" in names, y
    ep = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    assert ep, "no entry_points.txt"
    text = zipfile.ZipFile(wheel).read(ep[0]).decode()
    assert "lasil-pyg = lasil_pyg.cli:main" in text


def test_installed_layout(wheel, tmp_path):
    venv = tmp_path / "v"
    _run([sys.executable, "-m", "venv", "--without-pip", venv])
    py = venv / "bin" / "python"
    # install with this interpreter's pip into the fresh venv's prefix (no network, no deps)
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index",
          wheel])
    code = (
        "import importlib.util as u, json, site, os, sys\n"
        "sp = [p for p in site.getsitepackages() if p.startswith(sys.prefix)][0]\n"
        "spec = u.find_spec('lasil_pyg.models')\n"
        "print(json.dumps({'models': spec.origin if spec else None,"
        " 'top_models': u.find_spec('models') is not None,"
        " 'top_datamodules': u.find_spec('datamodules') is not None,"
        " 'top_callbacks': u.find_spec('callbacks') is not None,"
        " 'configs': (u.find_spec('lasil_pyg.configs') or None) and"
        " u.find_spec('lasil_pyg.configs').origin,"
        " 'sp': sp, 'listing': sorted(os.listdir(sp))}))\n"
    )
    import json

    info = json.loads(_run([py, "-I", "-c", code], cwd=tmp_path))
    sp = info["sp"]
    assert info["models"] and info["models"].startswith(sp), info["models"]
    assert info["configs"] and info["configs"].startswith(sp)
    assert not info["top_models"] and not info["top_datamodules"] and not info["top_callbacks"]
    assert not {"models", "datamodules", "callbacks", "configs"} & set(info["listing"])
    assert "lasil_pyg" in info["listing"]
    assert (venv / "bin" / "lasil-pyg").is_file()
