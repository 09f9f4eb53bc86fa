"""What counts as a number in an argument: Python and numpy integers and floats (``np.float32(290.0)`` is a heading
like ``290.0``), never a boolean (``True`` is an ``int`` in Python, but ``heading=True`` is a mistake, not 1 deg)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np


def is_real_number(value: Any) -> bool:
    """True for Python / numpy ints and floats (NaN and inf included), False for bools and everything else."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def is_integer(value: Any) -> bool:
    """A Python or numpy integer (not a bool, not a float that happens to be whole: 2.0 for a count is a mistake)."""
    return is_real_number(value) and isinstance(value, (int, np.integer))


def is_finite_number(value: Any) -> bool:
    """:func:`is_real_number` and finite."""
    return is_real_number(value) and math.isfinite(float(value))
