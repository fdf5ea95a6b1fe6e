"""Input checks shared by every public entry point: clear errors that name the field and range."""

from __future__ import annotations

import math

import numpy as np


def finite_number(field: str, value) -> float:
    """``value`` as a float; ValueError naming ``field`` unless it is a finite real number."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be a real number, got {value!r}") from None
    if not math.isfinite(number):
        raise ValueError(f"{field} must be finite, got {value!r}")
    return number


def positive(field: str, value, unit: str = "") -> float:
    number = finite_number(field, value)
    if number <= 0.0:
        raise ValueError(f"{field} must be > 0{_unit(unit)}, got {value!r}")
    return number


def non_negative(field: str, value, unit: str = "") -> float:
    number = finite_number(field, value)
    if number < 0.0:
        raise ValueError(f"{field} must be >= 0{_unit(unit)}, got {value!r}")
    return number


def in_range(field: str, value, low: float, high: float, *, low_open: bool, high_open: bool) -> float:
    """``value`` in the interval low..high (open or closed at each end)."""
    number = finite_number(field, value)
    ok_low = number > low if low_open else number >= low
    ok_high = number < high if high_open else number <= high
    if not (ok_low and ok_high):
        lb = "(" if low_open else "["
        hb = ")" if high_open else "]"
        raise ValueError(f"{field} must be in {lb}{low:g}, {high:g}{hb}, got {value!r}")
    return number


def vector3(field: str, value) -> np.ndarray:
    """A finite 3-vector as float64."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be 3 real numbers, got {value!r}") from None
    if array.shape != (3,):
        raise ValueError(f"{field} must have 3 components (x, y, z), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{field} must be finite, got {value!r}")
    return array


def vectors3(field: str, value, count: int) -> np.ndarray:
    """A finite (count, 3) array as float64."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be an array of 3-vectors") from None
    if array.ndim == 1 and array.shape == (3,):
        array = np.broadcast_to(array, (count, 3))
    if array.shape != (count, 3):
        raise ValueError(f"{field} must have shape ({count}, 3), got {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0, 0])
        raise ValueError(f"{field}[{bad}] is not finite: {array[bad].tolist()}")
    return np.array(array)


def positive_int(field: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{field} must be an integer >= 1, got {value!r}")
    if value < 1:
        raise ValueError(f"{field} must be an integer >= 1, got {value!r}")
    return int(value)


def non_negative_int(field: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{field} must be an integer >= 0, got {value!r}")
    return int(value)


def _unit(unit: str) -> str:
    return f" [{unit}]" if unit else ""


def boolean(field: str, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{field} must be True or False, got {value!r}")
    return bool(value)


MAX_COORDINATE = 1.0e5
"""|x| [m] of any position: float32 hash-grid cells and the compensated positions stay exact
well inside 100 km (parked factory slots sit at 1e4 m)."""
RADIUS_RANGE = (1.0e-6, 100.0)
"""Sphere radius [m]: below 1 um a sphere's inertia (0.4 m r^2) underflows float32."""
MAX_DENSITY = 1.0e6
"""rho [kg/m^3] (osmium is 2.26e4)."""
MAX_MODULUS = 1.0e13
"""E, G [Pa] (diamond is 1.2e12)."""


def at_most(field: str, number: float, high: float, unit: str = "") -> float:
    if number > high:
        raise ValueError(f"{field} must be <= {high:g}{_unit(unit)}, got {number!r}")
    return number


def float_array(field: str, value) -> np.ndarray:
    """``value`` as a float64 array; ValueError naming ``field`` if it is not numbers."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be real numbers, got {value!r}") from None


def radii(field: str, value, count: int) -> np.ndarray:
    """(count,) sphere radii [m] within RADIUS_RANGE, from one value or one per sphere."""
    array = float_array(field, value)
    if array.ndim > 1 or (array.ndim == 1 and array.shape[0] not in (1, count)):
        raise ValueError(f"{field} must have one value or {count}, got shape {array.shape}")
    array = np.broadcast_to(array, (count,)).copy()
    low, high = RADIUS_RANGE
    bad = ~(np.isfinite(array) & (array > 0.0))
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{field}[{k}] must be > 0 [m], got {float(array[k])!r}")
    out = np.flatnonzero((array < low) | (array > high))
    if len(out):
        k = int(out[0])
        side = f"<= {high:g}" if array[k] > high else f">= {low:g}"
        raise ValueError(f"{field}[{k}] must be {side} [m] (allowed [{low:g}, {high:g}]), got {float(array[k])!r}")
    return array


def within_reach(field: str, array: np.ndarray) -> np.ndarray:
    """Positions [m] within MAX_COORDINATE of the origin on every axis."""
    far = np.abs(array) > MAX_COORDINATE
    if far.any():
        k = int(np.argwhere(far)[0, 0])
        raise ValueError(f"{field}[{k}] must be within {MAX_COORDINATE:g} m of the origin on every axis, "
                         f"got {array[k].tolist()}")
    return array
