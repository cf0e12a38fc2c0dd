"""The optional compiled scene kernel, behind one accessor.

``setup.py`` builds ``lasil_pyg/scene/_frame_kernel.c`` where a C compiler exists. Its
functions (scene frames, route gathers and progress, the neighbour grid, the policy's input
normalisation, attention and world plan, the simulator's bookkeeping and LQR input) each
replace a few torch ops on the CPU, bit for bit, and each caller falls back to those torch
ops on a GPU, with gradients, or where the kernel is missing.

Every caller asks :func:`scene_kernel` when it runs (not at import), so:

- ``LASIL_PYG_PURE_SCENE=1`` switches all of them to the torch ops at once, at any time;
- a test can replace or count the calls of every compiled function in one place
  (``monkeypatch.setattr(lasil_pyg.scene.kernel, "_KERNEL", ...)``), which is how the tests
  check that a CPU rollout really runs the kernel it was sped up with.

Imports nothing of the package (it sits in the top layer with the scene layout).
"""

from __future__ import annotations

import os
from types import ModuleType

try:  # built by setup.py where a C compiler exists
    from lasil_pyg.scene import _frame_kernel as _KERNEL
except ImportError:  # not built: every caller uses its torch ops
    _KERNEL = None

PURE_SCENE_ENV = "LASIL_PYG_PURE_SCENE"
"""Set to anything but ``""`` or ``"0"`` to make every caller use its torch ops, not the
compiled kernel."""

__all__ = ["PURE_SCENE_ENV", "scene_kernel", "scene_kernel_built", "scene_kernel_off"]


def scene_kernel_off() -> bool:
    """Whether :data:`PURE_SCENE_ENV` switches the compiled kernel off."""
    return os.environ.get(PURE_SCENE_ENV, "") not in ("", "0")


def scene_kernel_built() -> bool:
    """Whether the compiled kernel is importable (built), switched off or not."""
    return _KERNEL is not None


def scene_kernel() -> ModuleType | None:
    """The compiled kernel module, or None where the torch ops run (not built, or switched
    off by :data:`PURE_SCENE_ENV`). Callers still check their own conditions (CPU,
    dtypes, no gradients)."""
    if _KERNEL is None or scene_kernel_off():
        return None
    return _KERNEL
