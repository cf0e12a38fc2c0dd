"""Shared fixtures: small synthetic inputs generated on the fly (never ../shared)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("WANDB_MODE", "offline")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `pytest -n auto` runs one worker per core: one intra-op thread each (set before torch
    # is imported; subprocesses the tests start inherit it), else the workers oversubscribe
    # the cores with torch's threads.
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _log_streams_outlive_the_test():
    """Libraries that add a ``StreamHandler`` when first imported (``lightning`` does, bound
    to ``sys.stderr``) keep the stream of the test that imported them: under ``capsys`` a
    buffer closed when that test ends, so a later test in the same process gets '--- Logging
    error ---' on its stderr. After every test, such handlers write to ``sys.stderr`` again
    (here pytest's own capture)."""
    yield
    import logging
    import sys

    loggers = [logging.getLogger()] + [lg for lg in logging.root.manager.loggerDict.values()
                                       if isinstance(lg, logging.Logger)]
    for lg in loggers:
        for h in lg.handlers:
            if (type(h) is logging.StreamHandler
                    and getattr(h.stream, "closed", False)):
                h.stream = sys.stderr  # not setStream: it flushes the closed stream


@pytest.fixture
def toy():
    """(PeriodData, StraightRoad) of ~40 vehicles on an analytic straight road."""
    from lasil_pyg.data.toy import make_toy_period

    return make_toy_period()


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory) -> Path:
    """A tiny synthetic raw dataset from SUMO (2 days x 2 one-minute periods, seed 3)."""
    from lasil_pyg.synth import generate

    return generate(preset="tiny", out=tmp_path_factory.mktemp("tiny_synth"), seed=3,
                    quiet=True)


def _count_kernel_calls(patcher, *names: str) -> list[str]:
    """Replace the compiled scene kernel (``lasil_pyg.scene.kernel._KERNEL``, which every
    caller reaches through ``scene_kernel()``) by a proxy whose functions ``names`` (all of
    them when none is named) append their name to the returned list, then run. ``patcher``
    is ``monkeypatch`` or one of its contexts (undone with it). Kernel not built: nothing is
    replaced and the list stays empty."""
    from lasil_pyg.scene import kernel as kernel_module

    calls: list[str] = []
    real = kernel_module._KERNEL
    if real is None:
        return calls

    class Counting:
        def __getattr__(self, attr):
            fn = getattr(real, attr)
            if names and attr not in names:
                return fn

            def counted(*args):
                calls.append(attr)
                return fn(*args)
            return counted

    patcher.setattr(kernel_module, "_KERNEL", Counting())
    return calls


@pytest.fixture
def count_kernel_calls():
    """``count(patcher, *names) -> list`` of the compiled scene kernel's calls (see
    :func:`_count_kernel_calls`)."""
    return _count_kernel_calls
