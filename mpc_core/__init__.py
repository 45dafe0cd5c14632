"""Parametric MPC as a differentiable function approximator for reinforcement learning.

The MPC scheme V_θ(s) (paper eq. V_NLP), its action-value twin Q_θ(s, a) (eq. Q_NLP, first
input fixed to a) and the policy π_θ(s) = u0* are solved with CasADi. Their sensitivities
come analytically from the primal-dual solution:

- ∇θV, ∇θQ (and ∂/∂s, ∂Q/∂a) are the gradient of the Lagrangian at the solution
  (eq. V_Q_gradient): `MPC.value_gradient`, `MPC.lagrangian_gradient`;
- ∂π/∂θ and ∂π/∂s follow from the implicit function theorem on the KKT conditions at the
  active set (`MPC.active_set`: multipliers cleaned, stage-0 constraints on x_0 = s treated
  as constants, ambiguous solutions polished by a Newton step). The KKT system is assembled
  from per-stage blocks and solved by a Riccati recursion, one adjoint solve per direction
  (`policy_vjp`) or per input (`policy_jacobian`); a singular stage block falls back to an
  LU of the full system (banded in the stage order; sparse and regularized if the system is
  singular), and such degenerate gradients are counted (`MPC.degenerate_gradients`,
  `Solution.degenerate`).

Per-stage Functions are compiled to C when a compiler is available and cached on disk.

Where things are (every public name is imported here):

    ocp.py            ParametricOCP, the problem
    transcription.py  _Transcription, its multiple-shooting NLP (V and Q)
    solution.py       Solution, ActiveSet, the statuses (Q_FROM_V, TIMEOUT_STATUS, ...)
    mpc.py            MPC, the façade: θ/p/p_stage, solve, warm starts (shift); methods from:
      solvers.py        solver names and settings, choose_solver, is_qp, the nlpsol calls
      parallel.py       solve_batch, parallel_map, choose_backend, worker and guard processes
      sensitivity.py    Lagrangian gradients, active sets and polishing, policy sensitivities
    sqp.py            _StructuredSQP, sqp_hpipm_direct's SQP loop
    hpipm.py          the HPIPM binding (ctypes); `python -m mpc_core.hpipm --fetch`
    kkt.py            _StageKKT, the stage-wise KKT system: blocks, Riccati, banded/sparse LU
    compile_cache.py  compiled per-stage Functions: cache_dir, c_compiler, compile_stats
    buffers.py        Functions on preallocated numpy buffers, the build lock
    layer.py          MPCLayer, the torch module
"""

from .compile_cache import CACHE_DIR_ENV, JIT_FLAGS, c_compiler, cache_dir, compile_stats
from .kkt import (BAND_MAX_HALF_WIDTH, BLOCKS_CACHE_SIZE, FACTORIZATION_CACHE_SIZE, ILL_CONDITIONED_GROWTH,
                  REFINEMENT_STEPS, REGULARIZATION)
from .layer import MPCLayer
from .mpc import MPC
from .ocp import ParametricOCP
from .parallel import (AUTO_BACKEND, FORK_AVAILABLE, PARALLEL_BACKENDS, PROCESS_AUTO_MIN_BATCH, PROCESS_MAX_CHUNK,
                       PROCESS_MIN_CHUNK, PROCESS_MIN_ITEMS, choose_backend)
from .sensitivity import AMBIGUITY_RATIO, POLISH_MAX_ITER, POLISH_TOL, REFINE_TOL
from .solution import (INTERRUPTED_STATUS, NONFINITE_STATUS, NONFINITE_STATUSES, Q_FROM_V, TIMEOUT_STATUS,
                       TIMEOUT_STATUSES, ActiveSet, Solution)
from .solvers import (AUTO_SOLVER, DEFAULT_MAX_ITER, DEFAULT_TIME_LIMIT, DEFAULT_TOL, DIRECT_MIN_HORIZON_STATES,
                      DIRECT_MIN_HORIZON_STATES_QP, DIRECT_OPTIONS, GUARDED_SOLVERS, HPIPM_MODE, HPIPM_MU0, HPIPM_TOL,
                      IPOPT_SUCCESS, SOLVERS, WARM_MU_INIT, choose_solver, is_qp)
from .sqp import HPIPM_TOL_COMP

__all__ = [
    # the problem, the MPC, what a solve returns, the torch layer
    "ParametricOCP", "MPC", "Solution", "ActiveSet", "MPCLayer",
    # choices made from the problem or the batch
    "choose_solver", "is_qp", "choose_backend",
    # the compile cache
    "cache_dir", "c_compiler", "compile_stats", "CACHE_DIR_ENV", "JIT_FLAGS",
    # solvers and their settings
    "SOLVERS", "AUTO_SOLVER", "DIRECT_MIN_HORIZON_STATES", "DIRECT_MIN_HORIZON_STATES_QP", "DEFAULT_TOL",
    "DEFAULT_MAX_ITER", "WARM_MU_INIT", "HPIPM_TOL", "HPIPM_MODE", "HPIPM_MU0", "DIRECT_OPTIONS", "HPIPM_TOL_COMP",
    "IPOPT_SUCCESS", "DEFAULT_TIME_LIMIT", "GUARDED_SOLVERS",
    # statuses
    "TIMEOUT_STATUS", "NONFINITE_STATUS", "INTERRUPTED_STATUS", "TIMEOUT_STATUSES", "NONFINITE_STATUSES", "Q_FROM_V",
    # active sets and KKT solves
    "AMBIGUITY_RATIO", "POLISH_TOL", "POLISH_MAX_ITER", "REFINE_TOL", "BLOCKS_CACHE_SIZE", "FACTORIZATION_CACHE_SIZE",
    "ILL_CONDITIONED_GROWTH", "REGULARIZATION", "REFINEMENT_STEPS", "BAND_MAX_HALF_WIDTH",
    # parallel batches
    "PARALLEL_BACKENDS", "AUTO_BACKEND", "PROCESS_AUTO_MIN_BATCH", "PROCESS_MIN_ITEMS", "PROCESS_MIN_CHUNK",
    "PROCESS_MAX_CHUNK", "FORK_AVAILABLE",
]
