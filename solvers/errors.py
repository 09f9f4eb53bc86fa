"""Exceptions raised by :mod:`solvers` for input that is wrong in shape or type.

Degenerate *geometry* (too few points, all outliers, NaNs inside otherwise well-formed arrays) is not an exception:
the solvers return a result with ``success=False`` and a ``reason``. Exceptions are for calls that can never work,
so the message says which argument is wrong and what it should be.

:class:`SolverInputError` is not a :class:`ValueError`: a caller that handles it handles exactly a wrong call into
``solvers``, and a ``ValueError`` from numpy or a back end inside a solver stays visible as what it is.
"""


class SolverInputError(Exception):
    """An argument has the wrong shape, dtype or type (e.g. keypoints of shape (N, 3) where (N, 2) is needed)."""
