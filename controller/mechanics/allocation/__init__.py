"""Tension allocation: one module per solver behind one signature (qpsolvers-style).

Every allocator has ``solve(A, b, lb, ub, ref=None) -> Solution`` for the problem
``A x = b, lb <= x <= ub`` (A: m x n wrench matrix, x: n cable tensions in N) with its own
objective: LP minimum sum (central at ties), PI minimum 2-norm ignoring bounds, QP minimum
|x - ref| with bounds on piqp, Exact the same QP in closed form for one degree of redundancy.
"""

from .exact import ExactAllocator
from .lp import LPAllocator
from .pi import PIAllocator
from .qp import QPAllocator
from .solution import Solution

ALLOCATORS = {"lp": LPAllocator, "pi": PIAllocator, "qp": QPAllocator, "exact": ExactAllocator}


def make_allocator(name: str, n: int = 4, m: int = 3, **kwargs):
    """An allocator by name ("qp", "lp", "pi", "exact") for n tensions and m equalities."""
    try:
        cls = ALLOCATORS[name]
    except KeyError:
        from protocol.errors import InputError

        raise InputError(f"unknown allocator {name!r} (expected one of {', '.join(ALLOCATORS)})") from None
    return cls(n, m, **kwargs)


__all__ = ["Solution", "LPAllocator", "PIAllocator", "QPAllocator", "ExactAllocator", "ALLOCATORS", "make_allocator"]
