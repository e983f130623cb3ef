"""Exceptions of wbc_avoid: one class per kind of misuse."""

from __future__ import annotations

import math
import numbers

import numpy as np


class WbcAvoidError(Exception):
    """Base class of every error raised by wbc_avoid."""


class RobotFileError(WbcAvoidError, FileNotFoundError):
    """A robot description file is missing or cannot be parsed."""


class UnknownNameError(WbcAvoidError, LookupError):
    """A frame, site, joint or body name does not exist in the model."""

    def __str__(self) -> str:  # LookupError would quote the message
        return str(self.args[0]) if self.args else ""


class ModelMismatchError(WbcAvoidError, ValueError):
    """Two descriptions of the same robot disagree (joint count, names, ordering)."""


class InvalidInputError(WbcAvoidError, ValueError):
    """An array argument has the wrong shape or holds a non-finite value."""


class SolverError(WbcAvoidError, RuntimeError):
    """A solver hit a numerical failure (non-finite values, no positive-definite Quu)."""


def finite_vector(value, size: int, what: str) -> np.ndarray:
    """``value`` as a float vector of ``size`` finite numbers, or InvalidInputError naming ``what``
    and the value."""
    try:
        v = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        v = None
    if v is None or v.shape != (size,) or not np.isfinite(v).all():
        raise InvalidInputError(f"{what} must be {size} finite numbers, got {value!r}")
    return v


def finite_number(value) -> bool:
    """Whether ``value`` is a finite real number: a Python or numpy int or float, not a bool (nor
    numpy's), a string or NaN/Inf. The one rule every input check of the package applies to a
    number (the configuration, observations, episode settings, perturbations, trajectory files)."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        return False
    return math.isfinite(value)
