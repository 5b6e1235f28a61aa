"""Exceptions raised at the public boundary, and the small checks that raise them.

Every error the library raises on bad input derives from :class:`GraphiteError`, and all of
them are also :class:`ValueError` so ``except ValueError`` keeps working.
"""

from __future__ import annotations

import dataclasses
import numbers
import os
import sys
import warnings

import numpy as np


class GraphiteError(Exception):
    """Root of every error raised by graphite_features."""


class InvalidPointCloudError(GraphiteError, ValueError):
    """A point cloud (or its normals) is empty, too small, non-finite, of the wrong shape or dtype."""


class InvalidArgumentError(GraphiteError, ValueError):
    """An argument other than the cloud is out of range (radius, seeds, sizes, ...)."""


class WeightsError(GraphiteError, ValueError, RuntimeError):
    """A weights file is missing, corrupt, truncated or incompatible with this version.

    Also a ValueError (a bad file was given) and a RuntimeError (loading failed), so either
    ``except`` clause catches it."""


class GraphiteWarning(UserWarning):
    """Soft problems: a registration that probably failed, a suspicious scale, a fallback taken."""


#: The package's folder: frames below it are the library's own, not the caller's.
_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__)) + os.sep


def warn(message: str, category: type[Warning] = GraphiteWarning) -> None:
    """``warnings.warn`` attributed to the caller's code: the first frame outside this package
    (the frame that called this function when there is none, as in a worker thread)."""
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE_DIR):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level + 1 if frame is not None else 2)


#: Another name for :class:`InvalidPointCloudError`: a bad input cloud.
InputError = InvalidPointCloudError


def from_fields(cls, d: dict):
    """``cls(**d)`` for a frozen config dataclass read from a file; unknown keys raise InvalidArgumentError."""
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise InvalidArgumentError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**d)


def check_positive(name: str, value: object, *, allow_inf: bool = False) -> float:
    """Return ``value`` as a float if it is a finite number > 0, else raise InvalidArgumentError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidArgumentError(f"{name} must be a positive number, got {value!r}")
    value = float(value)
    if not value > 0 or (value == float("inf") and not allow_inf) or value != value:
        raise InvalidArgumentError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def check_positive_int(name: str, value: object, *, minimum: int = 1) -> int:
    """Return ``value`` as an int if it is an integer >= ``minimum``, else raise InvalidArgumentError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidArgumentError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise InvalidArgumentError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_radius_scales(name: str, value: object) -> tuple[float, ...]:
    """``value`` as a tuple of positive finite floats (patch radii as multiples of one), else
    InvalidArgumentError naming ``name``; booleans are not numbers here."""
    try:
        items = tuple(value)
    except TypeError:
        items = None
    if not items or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) and np.isfinite(v) and v > 0
                            for v in items):
        raise InvalidArgumentError(f"{name} must be one or more positive finite numbers, got {value!r}")
    return tuple(float(v) for v in items)


def check_viewpoint(value: object, name: str = "viewpoint") -> np.ndarray:
    """Return ``value`` as a (3,) float64 array if it is three finite numbers, else raise InvalidArgumentError."""
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidArgumentError(f"{name} must be three numbers (x, y, z), got {value!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InvalidArgumentError(f"{name} must be three finite numbers (x, y, z), got {value!r}")
    return v


def check_transformation(value: object, name: str = "transformation", *, batched: bool | None = False) -> np.ndarray:
    """Return ``value`` as a float64 copy of a finite 4 x 4 matrix, else raise InvalidArgumentError.

    The one check of homogeneous transformations: ``assess_registration``, the pictures of
    :mod:`graphite_features.viz`, :mod:`graphite_features.metrics` and the benchmark harness use it.

    Args:
        value: an array-like, or anything with a ``.transformation`` (an Open3D ``RegistrationResult``).
        name: what the message calls it.
        batched: False: one (4, 4) matrix; True: a stack (B, 4, 4) with B >= 1; None: either
            (a stack may then be empty).

    Raises:
        InvalidArgumentError (a ValueError): not numbers, the wrong shape, or NaN / inf.
    """
    T = getattr(value, "transformation", value)
    try:
        T = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"{name} must be a (4, 4) matrix, got {type(T).__name__}") from exc
    one, stack = T.shape == (4, 4), T.ndim == 3 and T.shape[1:] == (4, 4)
    if batched is False and not one:
        raise InvalidArgumentError(f"{name} must be a (4, 4) matrix, got shape {T.shape}")
    if batched is True and not (stack and T.shape[0] >= 1):
        raise InvalidArgumentError(f"{name} must have shape (B, 4, 4) with B >= 1, got shape {T.shape}")
    if batched is None and not (one or stack):
        raise InvalidArgumentError(f"{name} must have shape (4, 4) or (B, 4, 4), got shape {T.shape}")
    if not np.isfinite(T).all():
        raise InvalidArgumentError(f"{name} holds NaN or inf")
    return T
