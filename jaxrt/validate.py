"""Field validators shared by the scene file loader, the Python builder and the render options.

Each takes `(value, where)` and returns the normalized value or raises `SceneError(where, ...)`,
where `where` names the file and key path.
"""

from __future__ import annotations

import math
from numbers import Real

from jaxrt.errors import SceneError


def _is_number(x) -> bool:
    return isinstance(x, Real) and not isinstance(x, bool)


def number(value, where, *, minimum=None, positive=False, maximum=None) -> float:
    if not _is_number(value):
        raise SceneError(where, f"expected a number, got {type(value).__name__} {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise SceneError(where, f"expected a finite number, got {value!r}")
    if positive and x <= 0:
        raise SceneError(where, f"expected a positive number, got {value!r}")
    if minimum is not None and x < minimum:
        raise SceneError(where, f"expected a number >= {minimum}, got {value!r}")
    if maximum is not None and x > maximum:
        raise SceneError(where, f"expected a number <= {maximum}, got {value!r}")
    return x


def integer(value, where, *, minimum=None, maximum=None) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise SceneError(where, f"expected an integer, got {type(value).__name__} {value!r}")
    if minimum is not None and value < minimum:
        raise SceneError(where, f"expected an integer >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise SceneError(where, f"expected an integer <= {maximum}, got {value!r}")
    return int(value)


def boolean(value, where) -> bool:
    if not isinstance(value, bool):
        raise SceneError(where, f"expected true or false, got {type(value).__name__} {value!r}")
    return value


def string(value, where) -> str:
    if not isinstance(value, str):
        raise SceneError(where, f"expected a string, got {type(value).__name__} {value!r}")
    return value


def table(value, where) -> dict:
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise SceneError(where, f"expected a table of name = value, got {type(value).__name__} {value!r}")
    return value


def choice(options):
    def check(value, where):
        string(value, where)
        if value not in options:
            raise SceneError(where, f"expected one of {', '.join(map(repr, options))}, got {value!r}")
        return value

    return check


def vector(n: int, *, nonnegative=False, nonzero=False):
    def check(value, where):
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != n:
            raise SceneError(where, f"expected a list of {n} numbers, got {value!r}")
        out = tuple(number(v, f"{where}[{i}]", minimum=0.0 if nonnegative else None) for i, v in enumerate(value))
        if nonzero and all(v == 0 for v in out):
            raise SceneError(where, f"expected a nonzero vector, got {value!r}")
        return out

    return check


vec3 = vector(3)
direction3 = vector(3, nonzero=True)


def color(value, where):
    """An RGB triple of nonnegative numbers; a single number means grey."""
    if _is_number(value):
        x = number(value, where, minimum=0.0)
        return (x, x, x)
    return vector(3, nonnegative=True)(value, where)


def optional(check):
    def run(value, where):
        return None if value is None else check(value, where)

    return run
