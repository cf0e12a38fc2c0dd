"""YAML experiment configs, installed as ``lasil_pyg.configs`` (see ``config_path``)."""

from importlib import resources
from pathlib import Path


def config_path(name: str) -> Path:
    """Path of a packaged config, e.g. ``config_path("demo_lasil.yaml")``."""
    path = Path(str(resources.files(__name__).joinpath(name)))
    if not path.is_file():
        available = sorted(p.name for p in path.parent.glob("*.yaml"))
        raise FileNotFoundError(f"no packaged config {name!r}; available: {available}")
    return path
