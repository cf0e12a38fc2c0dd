"""The package's import layering (docs/architecture.md, "Layers"), read from the source.

Every ``import`` statement counts, at module level or inside a function (``ast`` over the
package folders, installed names as in setup.cfg's ``package_dir``). The rules:

- ``lasil_pyg.models`` imports neither ``lasil_pyg.sim`` nor ``lasil_pyg.datamodules``,
  directly or through other modules;
- ``lasil_pyg.sim`` imports no ``lasil_pyg.models``, directly or through other modules;
- no import cycle among the package's modules;
- a module imports only from its own layer or the layers above it (:data:`LAYERS`).

The composition layer (the CLI modules) wires the layers together and may import anything;
it only has to stay out of cycles.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {
    "lasil_pyg": "lasil_pyg",
    "models": "lasil_pyg.models",
    "datamodules": "lasil_pyg.datamodules",
    "callbacks": "lasil_pyg.callbacks",
    "configs": "lasil_pyg.configs",
}
COMPOSITION = {"lasil_pyg.cli", "lasil_pyg.__main__", "lasil_pyg.train_cli",
               "lasil_pyg.evaluate", "lasil_pyg.demo", "lasil_pyg.whatif"}


def is_composition(module: str) -> bool:
    """CLI modules: ``*/cli.py`` and the top-level commands."""
    return module in COMPOSITION or module.endswith(".cli")


def _sources() -> dict[str, tuple[Path, bool]]:
    """Installed module name -> (file, is a package ``__init__``)."""
    out = {}
    for folder, package in FOLDERS.items():
        # compiled extension modules (``_*.c``, built by setup.py) are modules too, leaves
        # that import nothing of the package
        for path in sorted([*(ROOT / folder).rglob("*.py"), *(ROOT / folder).rglob("_*.c")]):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join([package, *parts])] = (path, is_pkg)
    return out


SOURCES = _sources()


def _known(name: str) -> str | None:
    """The longest prefix of ``name`` that is a module of the package (None: external)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in SOURCES:
            return cand
        parts.pop()
    return None


def imports_of(module: str) -> set[str]:
    """Internal modules imported anywhere in ``module`` (function-level imports included)."""
    path, is_pkg = SOURCES[module]
    if path.suffix == ".c":
        return set()
    package = module if is_pkg else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            # `from pkg import name`: the submodule when `name` is one, else `pkg` itself
            names = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in SOURCES else stem
                     for a in node.names]
        else:
            continue
        for name in names:
            target = _known(name)
            if target is not None and target != module:
                found.add(target)
    return found


GRAPH = {m: imports_of(m) for m in SOURCES}


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _reachable(start: str) -> dict[str, list[str]]:
    """Modules reachable from ``start`` with one import path to each (breadth first)."""
    paths = {start: [start]}
    todo = [start]
    while todo:
        cur = todo.pop(0)
        for nxt in sorted(GRAPH[cur]):
            if nxt not in paths:
                paths[nxt] = paths[cur] + [nxt]
                todo.append(nxt)
    return paths


def _violations(layer: str, forbidden: tuple[str, ...]) -> list[str]:
    bad = []
    for module in SOURCES:
        if not _in(module, layer) or is_composition(module):
            continue
        for target, path in _reachable(module).items():
            if any(_in(target, f) for f in forbidden):
                bad.append(" -> ".join(path))
    return bad


# docs/architecture.md, "Layers": a module imports only from its own layer or those above
# (smaller numbers); `models` and `sim` share layer 4 but must not import each other.
# A "package.module" key places one module of a package in another layer than its package:
# the scene layout and the period gathers depend only on `constants` (and torch), so the data
# and road layers use them (prepare's route progress, LightSchedule.state).
LAYERS = {
    "lasil_pyg": 1, "constants": 1, "features": 1, "validation": 1, "sim_config": 1,
    "replay": 1, "model_meta": 1, "configs": 1, "scene.layout": 1, "scene.gathers": 1,
    "scene.kernel": 1, "scene._frame_kernel": 1,  # the compiled module and its accessor
    "data": 2, "roads": 2, "synth": 2, "metrics": 2, "stats": 2, "figures": 2, "rl": 2,
    "eval_store": 2,
    "scene": 3,
    "models": 4, "sim": 4,
    "datamodules": 5, "callbacks": 5, "checkpoints": 5, "baselines": 5,
}


def layer_of(module: str) -> int:
    if is_composition(module):
        return 6
    parts = module.split(".")[1:] or [module]
    if ".".join(parts[:2]) in LAYERS:
        return LAYERS[".".join(parts[:2])]
    assert parts[0] in LAYERS, f"{module}: add its package to LAYERS (and docs/architecture.md)"
    return LAYERS[parts[0]]


def test_sources_found():
    assert {"lasil_pyg.models.lasil_module", "lasil_pyg.sim.simulator",
            "lasil_pyg.datamodules.replay", "lasil_pyg.callbacks.rollout"} <= set(SOURCES)
    # relative imports resolve to installed names
    assert "lasil_pyg.models.egat" in GRAPH["lasil_pyg.models.policy"]


def test_models_import_neither_sim_nor_datamodules():
    assert _violations("lasil_pyg.models", ("lasil_pyg.sim", "lasil_pyg.datamodules")) == []


def test_sim_imports_no_models():
    assert _violations("lasil_pyg.sim", ("lasil_pyg.models",)) == []


def test_layers_import_only_upwards():
    bad = []
    for module, targets in sorted(GRAPH.items()):
        for target in sorted(targets):
            lo, hi = layer_of(module), layer_of(target)
            side = lo == hi == 4 and module.split(".")[1] != target.split(".")[1]
            if hi > lo or side:
                bad.append(f"{module} (layer {lo}) -> {target} (layer {hi})")
    assert bad == []


def test_no_import_cycle():
    # Tarjan's strongly connected components; a component of more than one module is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert cycles == []


def test_checker_sees_violations():
    # the checks above would fail on the dependencies this layering removed
    def bad_graph(extra: dict[str, str]) -> list[str]:
        saved = {k: set(v) for k, v in GRAPH.items()}
        try:
            for src, dst in extra.items():
                GRAPH[src].add(dst)
            return (_violations("lasil_pyg.models", ("lasil_pyg.sim", "lasil_pyg.datamodules"))
                    + _violations("lasil_pyg.sim", ("lasil_pyg.models",)))
        finally:
            GRAPH.clear()
            GRAPH.update(saved)

    assert bad_graph({"lasil_pyg.models.lasil_module": "lasil_pyg.datamodules.replay"})
    assert bad_graph({"lasil_pyg.sim.simulator": "lasil_pyg.checkpoints"})  # transitive
    assert not bad_graph({"lasil_pyg.sim.cli": "lasil_pyg.checkpoints"})  # composition


def test_foundation_scene_modules_import_only_constants():
    # the layout and the gathers may be used by any layer: they import only `constants`
    # (the gathers also the accessor of the optional compiled kernel, both leaves)
    allowed = {"lasil_pyg.constants", "lasil_pyg.scene.kernel"}
    for module in ("lasil_pyg.scene.layout", "lasil_pyg.scene.gathers"):
        assert GRAPH[module] <= allowed, (module, GRAPH[module])
    assert GRAPH["lasil_pyg.scene.kernel"] == {"lasil_pyg.scene._frame_kernel"}
    assert GRAPH["lasil_pyg.scene._frame_kernel"] == set()
    for layer in ("lasil_pyg.data", "lasil_pyg.roads"):
        for module in SOURCES:
            if _in(module, layer):
                assert "lasil_pyg.features" not in GRAPH[module], module


def test_layout_and_constants_load_without_torch():
    code = ("import sys, lasil_pyg.constants, lasil_pyg.scene.layout, lasil_pyg.features; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "False"


def test_importing_models_loads_neither_sim_nor_datamodules():
    code = ("import sys, lasil_pyg.models, lasil_pyg.models.lasil_module; "
            "print(sorted(m for m in sys.modules if m.startswith(('lasil_pyg.sim.', "
            "'lasil_pyg.datamodules')) or m == 'lasil_pyg.sim'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_lasil_training_imports_no_torchrl():
    """TorchRL (and tensordict) load only with the RL baselines: LASIL's training module,
    data module, callbacks and simulator import neither (~1 s of start-up per command)."""
    code = ("import sys, lasil_pyg.models.lasil_module, lasil_pyg.callbacks, "
            "lasil_pyg.datamodules.pneuma, lasil_pyg.sim.simulator, lasil_pyg.rl; "
            "print(sorted(m for m in ('torchrl', 'tensordict') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_moved_names_importable_from_their_old_places():
    from lasil_pyg.baselines import calibration
    from lasil_pyg.baselines.cli import calibrate_cache
    from lasil_pyg.datamodules import LearnerReplayBuffer as from_package
    from lasil_pyg.datamodules.replay import LEARNER_KEYS, LearnerReplayBuffer
    from lasil_pyg.replay import LEARNER_KEYS as keys
    from lasil_pyg.replay import LearnerReplayBuffer as buffer
    from lasil_pyg.sim import SimConfig as from_sim
    from lasil_pyg.sim.postprocess import PROJECTIONS
    from lasil_pyg.sim.simulator import SimConfig
    from lasil_pyg.sim_config import PROJECTIONS as modes
    from lasil_pyg.sim_config import SimConfig as config

    assert LearnerReplayBuffer is from_package is buffer and LEARNER_KEYS is keys
    assert SimConfig is from_sim is config and PROJECTIONS is modes
    assert calibrate_cache is calibration.calibrate_cache
