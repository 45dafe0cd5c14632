"""What a solve returns: `Solution`, the `ActiveSet` its sensitivities use, and the statuses MPC
gives a solve that the solver did not end itself (time limit, non-finite start, interrupt, Q from V)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

TIMEOUT_STATUS = "Time_Limit_Exceeded"  # status of a solve that reached time_limit
NONFINITE_STATUS = "Non_finite_initial_point"  # status of a solve whose f or g is NaN/inf at its starting point
INTERRUPTED_STATUS = "Interrupted"  # status of a solve ended or skipped by MPC.interrupt()
# the solvers' own statuses of the same two causes (IPOPT's, sqp_hpipm_direct's)
TIMEOUT_STATUSES = (TIMEOUT_STATUS, "Maximum_WallTime_Exceeded", "Maximum_CpuTime_Exceeded")
NONFINITE_STATUSES = (NONFINITE_STATUS, "Invalid_Number_Detected", "Non_finite_step")
Q_FROM_V = "Q_from_V"  # status of a Q-solution taken from the V-solution at the same point (see MPC.solve)


@dataclasses.dataclass
class Solution:
    """One solve of the V-problem (action is None) or the Q-problem (u0 = action).

    Public fields: success, status, iterations, solve_time [s], u0 (nu,), value (float),
    x (N+1, nx), u (N, nu); timed_out, nonfinite: whether a solver call behind it (the first
    attempt or the IPOPT fallback) reached the time limit or met NaN/inf values. The primal-dual
    internals (w, lam_g, lam_x in the layout of the
    problem that was solved, and the parameter vector P = [s, a, θ, p]) make the solution
    a valid warm start and let the MPC compute sensitivities without re-solving.
    """

    success: bool
    status: str
    iterations: int
    solve_time: float
    u0: np.ndarray
    value: float
    x: np.ndarray
    u: np.ndarray
    kind: str  # "V" or "Q"
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    P: np.ndarray
    solver: str = "ipopt"
    g: np.ndarray | None = dataclasses.field(default=None, repr=False)  # constraint values at w (from the solver)
    timed_out: bool = False  # a solver call behind this solution reached MPC.time_limit (TIMEOUT_STATUSES)
    nonfinite: bool = False  # one met NaN/inf values of f or g (NONFINITE_STATUSES)
    _kkt: Any = dataclasses.field(default=None, repr=False, compare=False)  # cached ActiveSet

    @property
    def degenerate(self) -> bool:
        """True once a policy sensitivity of this solution met a singular or ill-conditioned
        KKT system (the gradient returned is a regularized best effort); see MPC.active_set."""
        return bool(self._kkt is not None and self._kkt.degenerate)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_kkt"] = None  # factorizations stay in the process that made them
        return state


@dataclasses.dataclass
class ActiveSet:
    """The active set of one solution and the primal-dual point its sensitivities use.

    Returned (and cached on the solution) by `MPC.active_set`. Masks are in the layout of
    the problem that was solved (`MPC.transcription(sol.kind)`):
        free (nw,) bool: the variable is not at an active bound;
        keep_rows (ng,) bool: equality or active inequality kept in the KKT system
            (stage-0 rows that act on fixed quantities only are constants, not kept);
        w (nw,), lam_g (ng,): the point of the sensitivities, the solver's solution with
            inactive multipliers set to zero, or its polished version (`polished`);
        polished: a Newton step on the identified active set refined the solution;
        degenerate: the KKT matrix was singular or ill-conditioned, or polishing found no
            consistent active set: gradients at this solution are best-effort (counted);
        riccati_singular: a stage block of the Riccati recursion was singular, so the
            adjoint solves take the LU of the full matrix.
    """

    free: np.ndarray
    keep_rows: np.ndarray
    w: np.ndarray
    lam_g: np.ndarray
    polished: bool = False
    degenerate: bool = False
    matrix: Any = None  # the full masked KKT matrix (fallback path) if SuperLU factorized it
    full_lu: Any = None  # the LU of the full masked KKT matrix (banded or sparse), once factorized
    regularized: bool = False  # full_lu factorizes the regularized matrix (K singular)
    counted: bool = False  # already counted in MPC.degenerate_gradients
    riccati_singular: bool = False

    def portable(self) -> "ActiveSet":
        """A copy without the factorization (which cannot leave its process) and the matrix."""
        return dataclasses.replace(self, matrix=None, full_lu=None)

    @property
    def mask(self) -> np.ndarray:
        """(nw + ng,) 1.0 for kept unknowns [free w, kept rows], 0.0 for masked ones."""
        return np.concatenate([self.free, self.keep_rows]).astype(float)
