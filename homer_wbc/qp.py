"""Small dense QP back-ends for one IK step: ``min 1/2 x^T H x + c^T x`` subject to
``lower <= x <= upper`` and optionally ``G x <= h``.

``solve`` returns ``x``, or ``None`` when the solver reports no solution. daqp and clarabel are
called directly (``qpsolvers`` without its per-call conversions); quadprog and osqp go through
``qpsolvers``. Back-ends keep scratch state: one per controller, not thread-safe.
"""

from __future__ import annotations

from typing import Protocol

import clarabel
import daqp
import numpy as np
import qpsolvers
import scipy.sparse

from homer_wbc.config import QPSOLVERS_SOLVERS, SOLVERS

_DAQP_INFINITY = 1e30  # what qpsolvers passes to daqp for a missing lower bound


class QpBackend(Protocol):
    name: str

    def solve(
        self,
        H: np.ndarray,
        c: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        G: np.ndarray | None = None,
        h: np.ndarray | None = None,
    ) -> np.ndarray | None: ...


class DaqpBackend:
    """``daqp.solve(H, f, A, bupper, blower, sense)``: the box as daqp's simple bounds, ``G``
    as general rows (``-1e30 <= G x <= h``)."""

    name = "daqp"

    def __init__(self, settings: dict[str, float]) -> None:
        self._solve = daqp.solve
        self._settings = settings
        self._no_rows: dict[int, np.ndarray] = {}
        self._sense: dict[int, np.ndarray] = {}
        self._no_lower: dict[int, np.ndarray] = {}

    def solve(self, H, c, lower, upper, G=None, h=None):
        n = c.shape[0]
        if G is None:
            rows = self._no_rows.get(n)
            if rows is None:
                rows = self._no_rows[n] = np.zeros((0, n))
            bupper, blower = upper, lower
        else:
            rows = G
            k = h.shape[0]
            no_lower = self._no_lower.get(k)
            if no_lower is None:
                no_lower = self._no_lower[k] = np.full(k, -_DAQP_INFINITY)
            bupper = np.concatenate([upper, h])
            blower = np.concatenate([lower, no_lower])
        m = bupper.shape[0]
        sense = self._sense.get(m)
        if sense is None:
            sense = self._sense[m] = np.zeros(m, dtype=np.intc)
        x, _, exitflag, _ = self._solve(H, c, rows, bupper, blower, sense, **self._settings)
        return x if exitflag > 0 else None


class ClarabelBackend:
    """Clarabel with the rows ``[I; -I; G] x <= [upper; -lower; h]`` in one non-negative cone,
    default settings overridden by ``settings`` (the problem ``qpsolvers`` builds).

    Matrices are passed with a fixed dense pattern (the upper triangle of ``H``, every entry of
    ``G``), so a solver built once per problem shape is reused through ``update`` with new
    values; every solve still starts from scratch."""

    name = "clarabel"

    def __init__(self, settings: dict[str, float]) -> None:
        self._clarabel = clarabel
        self._sparse = scipy.sparse
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        for key, value in settings.items():
            setattr(self._settings, key, value)
        # AlmostSolved: Clarabel met its reduced tolerances only (it can, at the tight tolerances
        # the controller asks for); the controller's final clip and collision check still apply.
        self._accepted = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
        self._solvers: dict[tuple[int, int], object] = {}
        self._triu: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _upper_triangle(self, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC ``(data, indices, indptr)`` of the upper triangle of ``H``, every entry stored."""
        n = H.shape[0]
        pattern = self._triu.get(n)
        if pattern is None:
            cols, rows = np.nonzero(np.tril(np.ones((n, n))))  # column-major order of the upper triangle
            indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
            pattern = self._triu[n] = (rows, cols, indptr)
        rows, cols, indptr = pattern
        return H[rows, cols], rows, indptr

    @staticmethod
    def _constraint_matrix(n: int, G: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC ``(data, indices, indptr)`` of ``[I; -I; G]``, every entry of ``G`` stored."""
        k = 0 if G is None else G.shape[0]
        data = np.empty((n, 2 + k))
        data[:, 0], data[:, 1] = 1.0, -1.0
        if k:
            data[:, 2:] = G.T
        columns = np.arange(n)[:, None]
        indices = np.concatenate([columns, n + columns, np.broadcast_to(2 * n + np.arange(k), (n, k))], axis=1)
        return data.ravel(), indices.ravel(), np.arange(0, n * (2 + k) + 1, 2 + k)

    def solve(self, H, c, lower, upper, G=None, h=None):
        n = c.shape[0]
        k = 0 if G is None else G.shape[0]
        P_data, P_indices, P_indptr = self._upper_triangle(H)
        A_data, A_indices, A_indptr = self._constraint_matrix(n, G)
        b = np.concatenate([upper, -lower]) if G is None else np.concatenate([upper, -lower, h])
        solver = self._solvers.get((n, k))
        if solver is None:
            P = self._sparse.csc_matrix((P_data, P_indices, P_indptr), shape=(n, n))
            A = self._sparse.csc_matrix((A_data, A_indices, A_indptr), shape=(2 * n + k, n))
            cones = [self._clarabel.NonnegativeConeT(2 * n + k)]
            solver = self._solvers[(n, k)] = self._clarabel.DefaultSolver(P, c, A, b, cones, self._settings)
        else:
            solver.update(P=P_data, q=c, A=A_data, b=b)
        result = solver.solve()
        if result.status not in self._accepted:
            return None
        return np.asarray(result.x)


class QpsolversBackend:
    """Any other ``qpsolvers`` solver (quadprog, osqp) through ``qpsolvers.solve_qp``."""

    def __init__(self, name: str, settings: dict[str, float]) -> None:
        if name not in qpsolvers.available_solvers:
            raise ValueError(
                f"QP solver {name!r} is not installed (pip install {name}; available: {sorted(qpsolvers.available_solvers)})"
            )
        self.name = name
        self._solve_qp = qpsolvers.solve_qp
        self._settings = settings

    def solve(self, H, c, lower, upper, G=None, h=None):
        return self._solve_qp(H, c, G, h, lb=lower, ub=upper, solver=self.name, **self._settings)


def make_qp_backend(name: str, settings: dict[str, float] | None = None) -> QpBackend:
    """The back-end called ``name`` (one of ``homer_wbc.config.SOLVERS``) with solver ``settings``."""
    settings = settings or {}
    if name == "daqp":
        return DaqpBackend(settings)
    if name == "clarabel":
        return ClarabelBackend(settings)
    if name in QPSOLVERS_SOLVERS:
        return QpsolversBackend(name, settings)
    raise ValueError(f"unknown QP solver {name!r}; choose one of {SOLVERS}")
