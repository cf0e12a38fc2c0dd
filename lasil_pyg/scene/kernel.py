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

It also says which of the kernel's two roundings of a 2-vector norm equals torch's in
this process (:func:`norm2_rounding`), for the functions that must match ``Tensor.norm``.

Imports nothing of the package (it sits in the top layer with the scene layout).
"""

from __future__ import annotations

import os
from types import ModuleType

import torch

try:  # built by setup.py where a C compiler exists
    from lasil_pyg.scene import _frame_kernel as _KERNEL
except ImportError:  # not built: every caller uses its torch ops
    _KERNEL = None

PURE_SCENE_ENV = "LASIL_PYG_PURE_SCENE"
"""Set to anything but ``""`` or ``"0"`` to make every caller use its torch ops, not the
compiled kernel."""

__all__ = ["PURE_SCENE_ENV", "norm2_rounding", "scene_kernel", "scene_kernel_built",
           "scene_kernel_off"]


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


_NORM_FUSED: list = []  # [fused_norm] once probed: which 2-vector norm torch computes


def norm2_rounding() -> bool | None:
    """The compiled kernel's ``fused_norm`` flag whose 2-vector norms equal torch's
    ``xy.norm(dim=1)`` of float32 ``[N, 2]`` in this process (ATen's vectorised kernels round
    it as ``sqrt(fma(y, y, x * x))``, the scalar ones as ``sqrt(x * x + y * y)``), probed
    once; None when the kernel is not built or not exactly one of the two agrees (callers
    then use the torch ops)."""
    kernel = scene_kernel()
    if kernel is None:
        return None
    if not _NORM_FUSED:
        _NORM_FUSED.append(_probe_norm2(kernel))
    return _NORM_FUSED[0]


def _probe_norm2(kernel) -> bool | None:
    """The ``fused_norm`` flag whose norms equal torch's on a fixed probe (2-vectors of all
    magnitudes, batch sizes that exercise vector bodies and scalar tails), or None unless
    exactly one does."""
    g = torch.Generator().manual_seed(0)
    with torch.inference_mode(False), torch.no_grad():
        agree = []
        for fused in (True, False):
            ok = True
            for n in (1, 3, 7, 8, 17, 64, 257, 1000):
                xy = torch.randn(n, 2, generator=g) * torch.logspace(-3, 3, n).unsqueeze(1)
                want = xy.norm(dim=1)
                got = torch.empty(n)
                kernel.norm2(xy.numpy(), got.numpy(), fused)
                ok = ok and torch.equal(got.view(torch.int32), want.view(torch.int32))
            if ok:
                agree.append(fused)
    return agree[0] if len(agree) == 1 else None
