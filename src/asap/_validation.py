"""Argument checks shared by the public API.

Every public constructor and entry point validates its inputs here, so that a bad
argument fails at once with a message naming it, instead of a NaN travelling on.
"""

from __future__ import annotations

import numpy as np


def as_vector(name: str, value, length: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 vector, checking its length."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a vector of numbers, got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D vector, got an array of shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name} must have length {length}, got length {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def as_square_matrix(name: str, value, size: int) -> np.ndarray:
    """Return ``value`` as a finite (size, size) float64 matrix.

    A scalar is taken as ``value * I`` and a vector as a diagonal.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a number, a vector or a matrix of numbers, "
                        f"got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape[0] != size:
            raise ValueError(f"{name} as a diagonal must have length {size}, got {arr.shape[0]}")
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise ValueError(f"{name} must be a ({size}, {size}) matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def as_symmetric(name: str, value, size: int, *, definite: bool) -> np.ndarray:
    """Return a symmetric positive (semi)definite matrix or raise naming ``name``."""
    arr = as_square_matrix(name, value, size)
    if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(arr).max())):
        raise ValueError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    scale = max(1.0, float(np.abs(eig).max()))
    if definite and eig.min() <= 1e-12 * scale:
        raise ValueError(
            f"{name} must be positive definite; its smallest eigenvalue is {eig.min():.3g}"
        )
    if not definite and eig.min() < -1e-10 * scale:
        raise ValueError(
            f"{name} must be positive semidefinite; its smallest eigenvalue is {eig.min():.3g}"
        )
    return 0.5 * arr + 0.5 * arr.T  # halves first: a sum of two 1e308 entries overflows


def as_positive(name: str, value, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite positive float or raise naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a number, got {value!r}") from exc
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        expected = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be a finite {expected} number, got {value!r}")
    return v


def as_names(name: str, names, length: int, default_prefix: str) -> tuple[str, ...]:
    """Return a tuple of ``length`` distinct names (defaults ``prefix0``, ``prefix1``...)."""
    if names is None:
        return tuple(f"{default_prefix}{i}" for i in range(length))
    names = tuple(str(n) for n in names)
    if len(names) != length:
        raise ValueError(f"{name} must hold {length} names, got {len(names)}")
    if len(set(names)) != length:
        raise ValueError(f"{name} must be distinct, got {names}")
    return names


def as_bounds(name: str, bounds, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (lower, upper) box bounds; ``None`` means unbounded."""
    if bounds is None:
        return np.full(size, -np.inf), np.full(size, np.inf)
    try:
        lower, upper = bounds
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a pair (lower, upper)") from exc
    parts = []
    for side, value in (("lower", lower), ("upper", upper)):
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name}: the {side} bound must be numbers, got {value!r}") from exc
        if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != size):
            raise ValueError(
                f"{name}: the {side} bound must be a scalar or hold {size} values (one per "
                f"entry), got shape {arr.shape}"
            )
        parts.append(np.broadcast_to(arr, (size,)).copy())
    lower, upper = parts
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
        raise ValueError(f"{name} must not contain NaN")
    bad = np.nonzero(lower > upper)[0]
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{name}: lower bound {lower[i]} exceeds upper bound {upper[i]} for entry {i}"
        )
    return lower, upper
