"""Up-front checks of user input: argparse types and constructor-argument checks.

Everything a user types (a command-line argument, a config value of the LightningModule or
the DataModule) is checked before any work starts, with a one-line message that names the
argument and the value, e.g. ``argument --seeds: must be an integer >= 1, got '0'`` or
``model.latent_dim must be an integer >= 1, got 0``.

Two layers share one core:

- argparse ``type=`` callables (:func:`positive_int`, :func:`non_negative_int`,
  :func:`int_in`, :func:`positive_float`, :func:`non_negative_float`, :func:`float_in`,
  :func:`seed`, :func:`device`): raise ``argparse.ArgumentTypeError``, which argparse
  reports as ``argument --NAME: MESSAGE``;
- :func:`require_int` / :func:`require_float` for constructors and library functions:
  raise ``ValueError("<name> must be ...")``.

:class:`OneLineArgumentParser` prints a parser error as one line (no usage block), as the
rest of ``lasil-pyg``'s user errors.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from numbers import Integral, Real
from typing import NoReturn

SEED_MAX = 2**31 - 1
"""Largest accepted seed (SUMO's ``--seed`` is a 32-bit signed int)."""
MAX_SIM_SECONDS = 24 * 3600.0
"""Longest simulated horizon a command accepts (one day): a longer one is a typo, and its
output arrays (steps x vehicles) would not fit in memory."""


# ----------------------------------------------------------------------------- core
def _bounds_text(lo: float | None, hi: float | None, lo_open: bool = False) -> str:
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"<= {hi:g}"
    return "finite"


def check_int(value: object, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int in ``[lo, hi]``; ``ValueError("must be an integer ...")`` else.

    Accepts ints, integral floats (``2.0``) and their string forms; never a bool.
    """
    b = _bounds_text(lo, hi)
    want = "must be an integer" if b == "finite" else f"must be an integer {b}"
    if isinstance(value, bool):
        raise ValueError(f"{want}, got {value!r}")
    if isinstance(value, str):
        text = value.strip()
        try:
            number: object = int(text)
        except ValueError:
            try:
                number = float(text)
            except ValueError:
                raise ValueError(f"{want}, got {value!r}") from None
    else:
        number = value
    if isinstance(number, Integral):
        out = int(number)
    elif isinstance(number, Real) and math.isfinite(float(number)) \
            and float(number).is_integer():
        out = int(float(number))
    else:
        raise ValueError(f"{want}, got {value!r}")
    if (lo is not None and out < lo) or (hi is not None and out > hi):
        raise ValueError(f"{want}, got {value!r}")
    return out


def check_float(value: object, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    b = _bounds_text(lo, hi, lo_open)
    want = "must be a finite number" if b == "finite" else f"must be a number {b}"
    if isinstance(value, bool):
        raise ValueError(f"{want}, got {value!r}")
    try:
        out = float(value.strip() if isinstance(value, str) else value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{want}, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{want}, got {value!r}")
    if lo is not None and (out <= lo if lo_open else out < lo):
        raise ValueError(f"{want}, got {value!r}")
    if hi is not None and out > hi:
        raise ValueError(f"{want}, got {value!r}")
    return out


def require_int(value: object, name: str, lo: int | None = 1, hi: int | None = None,
                optional: bool = False) -> int | None:
    """Constructor check: ``value`` as an int in ``[lo, hi]`` (None passes if ``optional``).

    Raises:
        ValueError: ``"<name> must be an integer >= 1, got 0"``.
    """
    if value is None and optional:
        return None
    try:
        return check_int(value, lo, hi)
    except ValueError as err:
        raise ValueError(f"{name} {err}") from None


def require_float(value: object, name: str, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, optional: bool = False) -> float | None:
    """Constructor check: ``value`` as a finite float in ``[lo, hi]`` / ``(lo, hi]``.

    Raises:
        ValueError: ``"<name> must be a number > 0, got -1"``.
    """
    if value is None and optional:
        return None
    try:
        return check_float(value, lo, hi, lo_open)
    except ValueError as err:
        raise ValueError(f"{name} {err}") from None


# ----------------------------------------------------------------------------- argparse types
def _as_type(fn: Callable[[str], object], name: str) -> Callable[[str], object]:
    def parse(text: str) -> object:
        try:
            return fn(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    parse.__name__ = name
    parse.__doc__ = f"argparse type: {name}"
    return parse


def int_in(lo: int | None = None, hi: int | None = None) -> Callable[[str], object]:
    """argparse type: an integer in ``[lo, hi]``."""
    return _as_type(lambda s: check_int(s, lo, hi), f"int_in({lo}, {hi})")


def float_in(lo: float | None = None, hi: float | None = None,
             lo_open: bool = False) -> Callable[[str], object]:
    """argparse type: a finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    return _as_type(lambda s: check_float(s, lo, hi, lo_open), f"float_in({lo}, {hi})")


positive_int = int_in(1)
"""argparse type: an integer >= 1 (counts: seeds, scenes, rollouts, workers, days)."""
non_negative_int = int_in(0)
"""argparse type: an integer >= 0 (e.g. ``--threads``, 0 = the library default)."""
seed = int_in(0, SEED_MAX)
"""argparse type: a seed in ``[0, 2**31 - 1]``."""
positive_float = float_in(0.0, lo_open=True)
"""argparse type: a finite float > 0."""
non_negative_float = float_in(0.0)
"""argparse type: a finite float >= 0."""
sim_seconds = float_in(0.0, MAX_SIM_SECONDS, lo_open=True)
"""argparse type: a simulated horizon in s, in ``(0, MAX_SIM_SECONDS]``."""
positive_int.__name__ = "positive_int"
non_negative_int.__name__ = "non_negative_int"
seed.__name__ = "seed"
positive_float.__name__ = "positive_float"
non_negative_float.__name__ = "non_negative_float"
sim_seconds.__name__ = "sim_seconds"


def check_device(text: str) -> str:
    """``text`` if torch accepts it as a device that exists here ("cpu", "cuda", "cuda:1")."""
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError, TypeError):
        raise ValueError(f"must be a torch device such as cpu, cuda or cuda:0, got {text!r}"
                         ) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{text!r}: no CUDA device is available on this machine "
                             "(use --device cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{text!r}: this machine has {torch.cuda.device_count()} CUDA "
                             "device(s)")
    elif dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(f"{text!r}: no MPS device is available on this machine")
    elif dev.type != "cpu":
        raise ValueError(f"device type {dev.type!r} is not supported (cpu, cuda, mps)")
    return text


device = _as_type(check_device, "device")
"""argparse type: a torch device that exists on this machine."""


# ----------------------------------------------------------------------------- parser
class OneLineArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``PROG: error: MESSAGE (see --help)``.

    Exit status 2, as argparse's own errors and the package's other user errors.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

