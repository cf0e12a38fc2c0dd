"""Per-(method, seed) evaluation results on disk, so that an interrupted ``evaluate`` resumes.

An evaluation of the paper's rows (SUMO, BC, LASIL, the ablations, the RL rows) over several
seeds runs for hours; each finished ``(method, seed)`` is written to ``OUT/partial/`` as soon
as it is done, and ``lasil-pyg evaluate ... --resume`` takes the finished ones back instead
of computing them again.

A stored result is reused only when its **fingerprint** matches: a SHA-256 over the cache's
manifest, the protocol settings (:class:`~lasil_pyg.evaluate.EvalConfig`), the protocol, the
seed and the method's own fingerprint (for a learned method the checkpoint file's SHA-256 and
its simulator settings, for SUMO the IDM calibration and SUMO settings; see
``RolloutFn.fingerprint``). A method without a fingerprint is always computed. Anything else
(another checkpoint, other settings, another cache) is computed again and overwrites the stale
file.

Format (no pickle; nothing loaded here can execute code): ``<stem>.npz`` holds the arrays
(maps, samples, the example rollout; ``np.load(allow_pickle=False)``) and ``<stem>.json`` the
scores, runtimes, the fingerprint and the array names; the JSON is written last, atomically,
and is what marks a result as complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1
_ARRAY_GROUPS = ("maps", "rec_maps", "samples", "example")


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _plain(x: Any) -> Any:
    """JSON-able form of dataclasses, paths, numpy scalars/arrays, tuples (for hashing)."""
    if is_dataclass(x) and not isinstance(x, type):
        return _plain(asdict(x))
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)  # e.g. Path, torch.device


def fingerprint(**parts: Any) -> str:
    """Hex SHA-256 of ``parts`` (dataclasses, dicts, numbers, strings), key order ignored."""
    text = json.dumps(_plain(parts), sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _stem(name: str, seed: int) -> str:
    """A file name for ``(name, seed)``: readable, and unique for different names."""
    slug = re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")[:40] or "method"
    tag = hashlib.sha256(name.encode()).hexdigest()[:8]
    return f"{slug}-{tag}.seed{int(seed)}"


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


class ResultStore:
    """The ``(method, seed)`` results of one evaluation in a folder.

    Args:
        root: folder (created when a result is saved), e.g. ``OUT/partial``.
        resume: take matching stored results back in :meth:`load` (without it
            :meth:`load` returns None: everything is computed, and saved again).
    """

    def __init__(self, root: str | Path, resume: bool = False):
        self.root = Path(root)
        self.resume = bool(resume)

    def paths(self, name: str, seed: int) -> tuple[Path, Path]:
        """(json, npz) paths of ``(name, seed)``."""
        stem = _stem(name, seed)
        return self.root / f"{stem}.json", self.root / f"{stem}.npz"

    def save(self, name: str, seed: int, digest: str, result) -> None:
        """Write ``result`` (a :class:`~lasil_pyg.evaluate.MethodResult`) under ``digest``."""
        self.root.mkdir(parents=True, exist_ok=True)
        js, npz = self.paths(name, seed)
        arrays: dict[str, np.ndarray] = {}
        extra: dict[str, Any] = {}
        for group in _ARRAY_GROUPS:
            for key, value in getattr(result, group).items():
                if isinstance(value, np.ndarray):
                    arrays[f"{group}.{key}"] = value
                else:  # e.g. example["period"]
                    extra.setdefault(group, {})[key] = _plain(value)
        def write_npz(path: Path) -> None:
            with open(path, "wb") as f:
                np.savez(f, **arrays)

        _write_atomic(npz, write_npz)
        meta = {"format": FORMAT_VERSION, "method": name, "seed": int(seed),
                "fingerprint": digest, "short": _plain(result.short),
                "long": _plain(result.long), "runtime": _plain(result.runtime),
                "arrays": sorted(arrays), "extra": extra}
        _write_atomic(js, lambda p: p.write_text(json.dumps(meta, indent=1, allow_nan=True)))

    def load(self, name: str, seed: int, digest: str) -> dict[str, Any] | None:
        """The stored fields of ``(name, seed)``'s :class:`~lasil_pyg.evaluate.MethodResult`
        (``short``, ``long``, ``runtime``, ``maps``, ``rec_maps``, ``samples``, ``example``)
        when resuming and its fingerprint is ``digest``; else None. A stored result that
        cannot be read raises ``ValueError`` naming the file."""
        js, npz = self.paths(name, seed)
        if not self.resume or not js.is_file():
            return None
        try:
            meta = json.loads(js.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"{js}: unreadable stored evaluation result ({err}); delete it "
                             f"or run without --resume") from err
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
            raise ValueError(f"{js}: not a stored evaluation result of format "
                             f"{FORMAT_VERSION}; delete it or run without --resume")
        if meta.get("fingerprint") != digest or meta.get("method") != name:
            return None  # another checkpoint / settings / cache: computed again
        try:
            with np.load(npz, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except (OSError, ValueError) as err:
            raise ValueError(f"{npz}: unreadable stored evaluation arrays ({err}); delete "
                             f"it or run without --resume") from err
        missing = sorted(set(meta.get("arrays", [])) - set(arrays))
        if missing:
            raise ValueError(f"{npz}: stored evaluation arrays {missing} are missing; delete "
                             f"it or run without --resume")
        out: dict[str, Any] = {"short": dict(meta["short"]), "long": dict(meta["long"]),
                               "runtime": [tuple(x) for x in meta["runtime"]],
                               **{group: {} for group in _ARRAY_GROUPS}}
        for key, value in arrays.items():
            group, _, field_name = key.partition(".")
            out[group][field_name] = value
        for group, values in meta.get("extra", {}).items():
            out[group].update(values)
        return out
