"""Chain of masses: the true gymnasium env and its parametric, deliberately imperfect MPC.

Paper section 5.1 (after Wirsching et al. 2006). ``n_mass`` balls are connected in a row by
``n_mass - 1`` massless links (non-isotropic springs with dampers):

* ball 0 is fixed at the origin,
* balls 1 .. n_mass-2 move freely under link forces, gravity and disturbance forces,
* ball n_mass-1 (the "end") is moved directly: the input ``u`` in R^3 is its velocity.

State (``nx = 6 * n_mass - 9``), all in SI units::

    x = [p_1, ..., p_{n_mass-1},   v_1, ..., v_{n_mass-2}]
         positions of the moving      velocities of the
         balls (3 each, m)            free balls (3 each, m/s)

Link ``i`` (i = 0 .. n_mass-2) joins ball ``i`` (left) and ball ``i+1`` (right). With
``dp = p_{i+1} - p_i`` and ``dv = v_{i+1} - v_i`` its force (per axis, ``⊙`` elementwise)

    F_i = k_i ⊙ (1 - l_i / ‖dp‖) ⊙ dp + d_i ⊙ dv        k_i, l_i, d_i in R^3

pulls ball i toward ball i+1 and ball i+1 toward ball i. A free ball j (link j on its
left, link j+1 on its right) accelerates as

    m_j a_j = F_{j+1} - F_j + w_j + m_j g,      g = [0, 0, -9.81] m/s^2.

The module has one place for the physics, :func:`chain_mass_ode`, used both by the env
(true parameters, random disturbance) and by :func:`make_mpc` (nominal parameters, no
disturbance), and a pure RK4 step :func:`rk4`.

Task: from a random resting configuration (end ball at a random point of a box around the
reference end point, the free balls at their static equilibrium) bring the chain to the
reference resting configuration. Stage cost (reward = -stage cost)

    L(x, u) = 0.5 (x - x_ref)ᵀ diag(W_X) (x - x_ref) + 0.5 uᵀ diag(W_U) u
              [+ VIOLATION_WEIGHT * sum(max(0, z_min - z_j))   if a floor z_min is set]
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Iterable, Sequence

import casadi as ca
import gymnasium as gym
import numpy as np

from envs import QLearningDefaults, TaskDefaults

# --------------------------------------------------------------------------------------
# Constants (SI units)
# --------------------------------------------------------------------------------------
DT_S = 0.1  # env step and MPC discretisation interval [s]
N_STEPS = 100  # steps per episode (truncated afterwards)
N_SUBSTEPS_TRUE = 4  # RK4 substeps per env step for the true system
N_MASS_DEFAULT = 3  # number of balls, fixed and end ball included
GRAVITY_M_PER_S2 = np.array([0.0, 0.0, -9.81])  # gravitational acceleration [m/s^2]
U_MAX_M_PER_S = 1.0  # bound on each component of the end ball's velocity [m/s]

# Nominal model (the MPC's): per link and axis
MASS_KG = 0.033  # mass of each free ball [kg]
NOMINAL_K_N_PER_M = np.array([1.0, 1.0, 1.0])  # spring stiffness [N/m]
NOMINAL_L_M = np.array([0.033, 0.033, 0.033])  # spring rest length [m]
NOMINAL_D_N_S_PER_M = np.array([0.1, 0.1, 0.1])  # damping [N s/m]

# True system (the env's): stiffer (+10..30 %), longer (+10 %), differently damped
# springs, and a random disturbance force on every free ball, uniform in
# [-TRUE_W_MAX_N, TRUE_W_MAX_N]^3, drawn anew each step (the nominal model has none).
TRUE_K_N_PER_M = np.array([1.2, 1.1, 1.3])  # [N/m]
TRUE_L_M = np.array([0.0363, 0.0363, 0.0363])  # [m]
TRUE_D_N_S_PER_M = np.array([0.08, 0.08, 0.12])  # [N s/m]
TRUE_W_MAX_N = 0.03  # [N]; a ball's weight is 0.33 N

# Task
REF_LINK_SPAN_M = 0.2  # reference end point = [REF_LINK_SPAN_M * (n_mass - 1), 0, 0] [m]
INIT_END_BOX_M = np.array([0.15, 0.15, 0.15])  # initial end point: ref ± this box [m]
COST_W_POS = 10.0  # weight on squared position error [1/m^2]
COST_W_VEL = 0.1  # weight on squared velocity error [s^2/m^2]
COST_W_U = 0.01  # weight on squared input [s^2/m^2]
VIOLATION_WEIGHT = 100.0  # linear penalty on floor violation (only if z_min is set) [1/m]

ArrayLike = Any  # float, sequence, np.ndarray, ca.DM, ca.SX or ca.MX


# --------------------------------------------------------------------------------------
# Dimensions and state layout
# --------------------------------------------------------------------------------------
def n_states(n_mass: int) -> int:
    """State dimension nx = 3 (n_mass - 1) positions + 3 (n_mass - 2) velocities."""
    if int(n_mass) != n_mass or n_mass < 3:
        raise ValueError(f"n_mass must be an integer >= 3, got {n_mass!r}")
    return 6 * int(n_mass) - 9


def n_mass_from_nx(nx: int) -> int:
    """Inverse of :func:`n_states`."""
    if (nx + 9) % 6 != 0 or nx < 9:
        raise ValueError(f"nx = {nx} is not 6 * n_mass - 9 for an n_mass >= 3")
    return (nx + 9) // 6


def positions(x: np.ndarray, n_mass: int) -> np.ndarray:
    """Positions of the moving balls 1 .. n_mass-1, shape (n_mass - 1, 3) [m]."""
    return np.asarray(x)[: 3 * (n_mass - 1)].reshape(n_mass - 1, 3)


def velocities(x: np.ndarray, n_mass: int) -> np.ndarray:
    """Velocities of the free balls 1 .. n_mass-2, shape (n_mass - 2, 3) [m/s]."""
    return np.asarray(x)[3 * (n_mass - 1) :].reshape(n_mass - 2, 3)


def reference_end_position(n_mass: int) -> np.ndarray:
    """Reference position of the end ball, shape (3,) [m]: level with the origin."""
    return np.array([REF_LINK_SPAN_M * (n_mass - 1), 0.0, 0.0])


def cost_weights(n_mass: int) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal stage-cost weights (W_X (nx,), W_U (3,)) of the env."""
    w_x = np.concatenate(
        [np.full(3 * (n_mass - 1), COST_W_POS), np.full(3 * (n_mass - 2), COST_W_VEL)]
    )
    return w_x, np.full(3, COST_W_U)


# --------------------------------------------------------------------------------------
# Physics (one place, symbolic or numeric)
# --------------------------------------------------------------------------------------
def _is_symbolic(*args: Any) -> bool:
    return any(isinstance(a, (ca.SX, ca.MX)) for a in args)


def _column(a: ArrayLike) -> ca.DM | ca.SX | ca.MX:
    """Casadi column vector of any array-like (numpy arrays become DM)."""
    if isinstance(a, (ca.SX, ca.MX, ca.DM)):
        return ca.vec(a) if a.shape[1] != 1 else a
    return ca.DM(np.asarray(a, dtype=float).reshape(-1, 1))


def _link_array(value: ArrayLike, n_links: int, name: str) -> np.ndarray:
    """Broadcast a link parameter to shape (n_links, 3)."""
    arr = np.asarray(value, dtype=float)
    if arr.size not in (1, 3, 3 * n_links):
        raise ValueError(f"{name}: expected 1, 3 or {3 * n_links} values, got shape {arr.shape}")
    return np.broadcast_to(arr.reshape(-1, 3) if arr.size > 1 else arr, (n_links, 3)).copy()


def _per_link(param: ArrayLike, n_links: int, name: str) -> list:
    """Split a link parameter into n_links 3-vectors (column, casadi type).

    Accepted: a scalar (same for all links and axes), 3 values (same for all links),
    shape (n_links, 3), or n_links * 3 values (row-major: link i is entries 3i .. 3i+2).
    """
    if isinstance(param, (ca.SX, ca.MX, ca.DM)):
        rows, cols = param.shape
        if (rows, cols) == (n_links, 3):
            return [param[i, :].T for i in range(n_links)]
        if rows * cols == 1:
            return [param * ca.DM.ones(3, 1)] * n_links
        vec = ca.vec(param)
        if rows * cols == 3:
            return [vec] * n_links
        if rows * cols == 3 * n_links and 1 in (rows, cols):
            return [vec[3 * i : 3 * i + 3] for i in range(n_links)]
    else:
        arr = _link_array(param, n_links, name)
        return [ca.DM(arr[i].reshape(3, 1)) for i in range(n_links)]
    raise ValueError(
        f"{name}: expected a scalar, 3 values, shape ({n_links}, 3) or {3 * n_links} values,"
        f" got shape {getattr(param, 'shape', np.shape(param))}"
    )


def _per_free_ball(param: ArrayLike, n_free: int, width: int, name: str) -> list:
    """Split a per-free-ball parameter into n_free pieces of `width` entries each."""
    col = _column(param)
    if col.shape[0] == 1 and width == 1:
        return [col] * n_free
    if col.shape[0] == width * n_free:
        return [col[width * j : width * j + width] for j in range(n_free)]
    raise ValueError(f"{name}: expected {width * n_free} values, got {col.shape[0]}")


def chain_mass_ode(
    x: ArrayLike,
    u: ArrayLike,
    k: ArrayLike = NOMINAL_K_N_PER_M,
    l: ArrayLike = NOMINAL_L_M,
    d: ArrayLike = NOMINAL_D_N_S_PER_M,
    m: ArrayLike = MASS_KG,
    w: ArrayLike | None = None,
    n_mass: int | None = None,
) -> Any:
    """Continuous-time chain dynamics xdot = f(x, u; k, l, d, m, w).

    Args:
        x: state (nx,) = [positions of balls 1..n_mass-1 (m), velocities of free balls (m/s)].
        u: velocity of the end ball (3,) [m/s].
        k, l, d: stiffness [N/m], rest length [m], damping [N s/m] per link and axis:
            scalar, (3,), (n_mass-1, 3) or (3 (n_mass-1),) row-major.
        m: mass of each free ball [kg]: scalar or (n_mass-2,).
        w: disturbance force on each free ball (3 (n_mass-2),) [N]; None means zero.
        n_mass: number of balls; inferred from len(x) if None.

    Returns:
        xdot (nx,): a casadi expression (column) if any argument is SX/MX, else np.ndarray.
    """
    symbolic = _is_symbolic(x, u, k, l, d, m, w)
    X, U = _column(x), _column(u)
    n = n_mass_from_nx(X.shape[0]) if n_mass is None else int(n_mass)
    if X.shape[0] != n_states(n) or U.shape[0] != 3:
        raise ValueError(f"expected x ({n_states(n)},) and u (3,), got {X.shape}, {U.shape}")
    n_links, n_free = n - 1, n - 2
    offset_v = 3 * n_links

    zero = ca.DM.zeros(3, 1)
    pos = [zero] + [X[3 * i : 3 * i + 3] for i in range(n_links)]
    vel = [zero] + [X[offset_v + 3 * j : offset_v + 3 * j + 3] for j in range(n_free)] + [U]
    K, L, D = (_per_link(p, n_links, nm) for p, nm in ((k, "k"), (l, "l"), (d, "d")))
    M = _per_free_ball(m, n_free, 1, "m")
    W = [zero] * n_free if w is None else _per_free_ball(w, n_free, 3, "w")
    g = ca.DM(GRAVITY_M_PER_S2.reshape(3, 1))

    forces = []
    for i in range(n_links):
        dp, dv = pos[i + 1] - pos[i], vel[i + 1] - vel[i]
        length = ca.sqrt(ca.sumsqr(dp))
        forces.append(K[i] * (1 - L[i] / length) * dp + D[i] * dv)
    acc = [(forces[j + 1] - forces[j] + W[j]) / M[j] + g for j in range(n_free)]

    xdot = ca.vertcat(*vel[1:], *acc)
    return xdot if symbolic else np.asarray(ca.DM(xdot), dtype=float).ravel()


def rk4(ode: Callable[[Any, Any], Any], x: Any, u: Any, dt: float, n_substeps: int = 1) -> Any:
    """Classic Runge-Kutta-4 step(s) of `ode(x, u) -> xdot` over dt [s], u held constant.

    Pure: works on casadi expressions and numpy arrays alike (whatever `ode` accepts).
    """
    h = dt / n_substeps
    for _ in range(n_substeps):
        k1 = ode(x, u)
        k2 = ode(x + h / 2 * k1, u)
        k3 = ode(x + h / 2 * k2, u)
        k4 = ode(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


# --------------------------------------------------------------------------------------
# Resting configurations (static equilibrium of the free balls)
# --------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _rest_rootfinder(n_mass: int) -> ca.Function:
    """Newton rootfinder (built once per n_mass) for the free balls' rest positions.

    (z0 (3 n_free,), params = [p_end (3), k (3 n_links), l (3 n_links), m (n_free),
    w (3 n_free)]) -> z (3 n_free,) with zero acceleration of every free ball at rest.
    """
    n_links, n_free = n_mass - 1, n_mass - 2
    z = ca.SX.sym("z", 3 * n_free)
    p_end, k, l = ca.SX.sym("p_end", 3), ca.SX.sym("k", 3 * n_links), ca.SX.sym("l", 3 * n_links)
    m, w = ca.SX.sym("m", n_free), ca.SX.sym("w", 3 * n_free)
    x_rest = ca.vertcat(z, p_end, ca.SX.zeros(3 * n_free))
    xdot = chain_mass_ode(x_rest, ca.SX.zeros(3), k, l, 0.0, m, w, n_mass=n_mass)
    residual = xdot[3 * n_links :]  # accelerations of the free balls [m/s^2]
    params = ca.vertcat(p_end, k, l, m, w)
    return ca.rootfinder(
        f"chain_rest_{n_mass}",
        "newton",
        {"x": z, "p": params, "g": residual},
        {"abstol": 1e-12, "max_iter": 100, "error_on_fail": False},
    )


def _linear_spring_guess(
    p_end: np.ndarray, k: np.ndarray, m: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """Rest positions for zero rest lengths (linear per axis), shape (3 n_free,).

    k (n_links, 3), m (n_free,), w (n_free, 3). Balance of free ball j, per axis:
    k_{j+1} (p_{j+2} - p_{j+1}) - k_j (p_{j+1} - p_j) + w_j + m_j g = 0, p_0 = 0, p_end given.
    """
    n_free = m.size
    z = np.zeros((n_free, 3))
    for axis in range(3):
        ka = k[:, axis]
        a = np.diag(ka[:-1] + ka[1:]) - np.diag(ka[1:-1], 1) - np.diag(ka[1:-1], -1)
        b = w[:, axis] + m * GRAVITY_M_PER_S2[axis]
        b[-1] += ka[-1] * p_end[axis]
        z[:, axis] = np.linalg.solve(a, b)
    return z.ravel()


def resting_state(
    end_position: ArrayLike,
    n_mass: int = N_MASS_DEFAULT,
    k: ArrayLike = TRUE_K_N_PER_M,
    l: ArrayLike = TRUE_L_M,
    m: ArrayLike = MASS_KG,
    w: ArrayLike | None = None,
) -> np.ndarray:
    """Resting state (nx,) with the end ball at `end_position` (3,) [m], zero velocities.

    The free balls sit at the static equilibrium of link forces, gravity and the constant
    force w (3 (n_mass-2),) [N] (zero if None) for the given k, l (per link, see
    :func:`chain_mass_ode`) and m. Defaults are the TRUE parameters. Raises RuntimeError if
    Newton's method does not converge.
    """
    n_links, n_free = n_mass - 1, n_mass - 2
    p_end = np.asarray(end_position, dtype=float).reshape(3)
    k_arr, l_arr = _link_array(k, n_links, "k"), _link_array(l, n_links, "l")
    m_arr = np.broadcast_to(np.asarray(m, float), (n_free,)).copy()
    w_arr = np.zeros((n_free, 3)) if w is None else np.asarray(w, float).reshape(n_free, 3)

    guess = _linear_spring_guess(p_end, k_arr, m_arr, w_arr)
    params = np.concatenate([p_end, k_arr.ravel(), l_arr.ravel(), m_arr, w_arr.ravel()])
    solver = _rest_rootfinder(n_mass)
    z = np.asarray(solver(guess, params), dtype=float).ravel()
    x = np.concatenate([z, p_end, np.zeros(3 * n_free)])
    acc = chain_mass_ode(x, np.zeros(3), k_arr, l_arr, 0.0, m_arr, w_arr.ravel(), n_mass)
    if not np.all(np.isfinite(z)) or np.max(np.abs(acc)) > 1e-8:
        raise RuntimeError(f"no rest configuration found for end position {p_end}")
    return x


def reference_state(n_mass: int = N_MASS_DEFAULT) -> np.ndarray:
    """The task's reference: resting state (nx,) of the TRUE chain at the reference end."""
    return resting_state(reference_end_position(n_mass), n_mass)


# --------------------------------------------------------------------------------------
# Environment (the true system)
# --------------------------------------------------------------------------------------
def _true_step_function(n_mass: int) -> ca.Function:
    """(x (nx,), u (3,), w (3 n_free,)) -> x_next (nx,): RK4 of the true chain over DT_S."""
    nx = n_states(n_mass)
    x, u, w = ca.SX.sym("x", nx), ca.SX.sym("u", 3), ca.SX.sym("w", 3 * (n_mass - 2))

    def ode(xx: ca.SX, uu: ca.SX) -> ca.SX:
        return chain_mass_ode(
            xx, uu, TRUE_K_N_PER_M, TRUE_L_M, TRUE_D_N_S_PER_M, MASS_KG, w, n_mass=n_mass
        )

    x_next = rk4(ode, x, u, DT_S, N_SUBSTEPS_TRUE)
    return ca.Function(f"chain_true_step_{n_mass}", [x, u, w], [x_next])


def floor_violation(x: np.ndarray, n_mass: int, z_min: float | None) -> float:
    """Sum over the free balls of max(0, z_min - z_j) [m]; 0.0 if z_min is None."""
    if z_min is None:
        return 0.0
    z_free = positions(x, n_mass)[:-1, 2]
    return float(np.sum(np.maximum(0.0, z_min - z_free)))


class ChainMassEnv(gym.Env):
    """Chain of `n_mass` balls; the action is the end ball's velocity (3,) in [-1, 1] m/s.

    True system: TRUE_K/L/D springs, MASS_KG balls, a fresh uniform disturbance force in
    [-disturbance_max, disturbance_max]^3 on every free ball each step, RK4 with
    N_SUBSTEPS_TRUE substeps per DT_S. An episode starts from a resting configuration with
    the end ball uniformly in reference_end_position ± INIT_END_BOX_M (or at
    ``options["end_position"]``) and is truncated after N_STEPS steps.

    reward = -L(s, a) with the current state s and action a (see module docstring);
    info["stage_cost"] = L(s, a), info["constraint_violation"] = floor violation of s
    (0.0 without a floor), info["disturbance"] = the force applied during the step.
    """

    metadata = {"render_modes": [], "render_fps": int(round(1 / DT_S))}

    def __init__(
        self,
        n_mass: int = N_MASS_DEFAULT,
        disturbance_max: float = TRUE_W_MAX_N,
        z_min: float | None = None,
        max_episode_steps: int = N_STEPS,
    ) -> None:
        self.n_mass = int(n_mass)
        self.nx = n_states(self.n_mass)
        self.dt = DT_S
        self.disturbance_max = float(disturbance_max)
        self.z_min = z_min
        self.max_episode_steps = int(max_episode_steps)
        self.reference_end = reference_end_position(self.n_mass)
        self.reference_state = reference_state(self.n_mass)  # builds the rootfinder once
        self.w_x, self.w_u = cost_weights(self.n_mass)
        self._step_fn = _true_step_function(self.n_mass)

        self.action_space = gym.spaces.Box(-U_MAX_M_PER_S, U_MAX_M_PER_S, (3,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.nx,), np.float64)
        self.state = self.reference_state.copy()
        self._t = 0

    def stage_cost(self, s: np.ndarray, a: np.ndarray) -> float:
        """L(s, a): 0.5 weighted squared distance to the reference + input cost + penalty."""
        e = np.asarray(s, float) - self.reference_state
        a = np.asarray(a, float)
        quadratic = 0.5 * (e @ (self.w_x * e) + a @ (self.w_u * a))
        return float(quadratic + VIOLATION_WEIGHT * floor_violation(s, self.n_mass, self.z_min))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if "end_position" in options:
            end = np.asarray(options["end_position"], dtype=float).reshape(3)
        else:
            end = self.reference_end + self.np_random.uniform(-INIT_END_BOX_M, INIT_END_BOX_M)
        self.state = resting_state(end, self.n_mass)
        self._t = 0
        return self.state.copy(), {"end_position": end}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=float).reshape(3), -U_MAX_M_PER_S, U_MAX_M_PER_S)
        cost = self.stage_cost(self.state, a)
        violation = floor_violation(self.state, self.n_mass, self.z_min)
        w = self.np_random.uniform(
            -self.disturbance_max, self.disturbance_max, 3 * (self.n_mass - 2)
        )
        self.state = np.asarray(self._step_fn(self.state, a, w), dtype=float).ravel()
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        info = {"stage_cost": cost, "constraint_violation": violation, "disturbance": w}
        return self.state.copy(), -cost, False, truncated, info


# --------------------------------------------------------------------------------------
# Parametric MPC (nominal model)
# --------------------------------------------------------------------------------------
LEARNABLE = ("Q", "R", "k", "l", "d", "m")  # accepted entries of make_mpc(learn=...)
_LEARN_ALIASES = {"q_diag": "Q", "r_diag": "R"}


def _normalize_learn(learn: Iterable[str]) -> set[str]:
    if isinstance(learn, str):
        learn = (learn,)
    chosen = {_LEARN_ALIASES.get(name, name) for name in learn}
    unknown = chosen - set(LEARNABLE)
    if unknown:
        raise ValueError(f"unknown learnable entries {sorted(unknown)}; choose from {LEARNABLE}")
    return chosen


def make_mpc(
    N: int = 20,
    solver: str | None = None,
    learn: Sequence[str] = ("Q", "R"),
    n_mass: int = N_MASS_DEFAULT,
    dense_cost: bool = False,
    gamma: float = 1.0,
    mass: ArrayLike = MASS_KG,
    k: ArrayLike = NOMINAL_K_N_PER_M,
    l: ArrayLike = NOMINAL_L_M,
    d: ArrayLike = NOMINAL_D_N_S_PER_M,
    x_ref: ArrayLike | None = None,
    z_min: float | None = None,
    h_weight: float = VIOLATION_WEIGHT,
    terminal_scale: float = 1.0,
    n_substeps: int = 1,
    **mpc_options: Any,
):
    """MPC of the chain with the NOMINAL model (no disturbance), multiple shooting + RK4.

    OCP: dynamics x+ = RK4(chain_mass_ode(·; k, l, d, m), DT_S, n_substeps), stage cost
    0.5 (x - x_ref)ᵀ Q (x - x_ref) + 0.5 uᵀ R u, terminal cost terminal_scale * 0.5
    (x - x_ref)ᵀ Q (x - x_ref), |u_i| ≤ U_MAX_M_PER_S, and, if z_min is given, the relaxed
    floor h = z_min - z_j ≤ 0 for every free ball (slack penalty h_weight).

    solver: None: "auto" (mpc_core.choose_solver: sqp_hpipm for small N·nx, sqp_hpipm_direct for
    large, IPOPT as fallback on failure), or "ipopt" when a floor z_min is set (the SQPs take no
    terminal constraints). "auto" or any name of mpc_core.SOLVERS may be given.

    θ (learnable, mpc.theta_names) is the subset of these selected by `learn`:
        dense_cost=False: "q_diag" (nx,), "r_diag" (3,)   (learn "Q" / "R")
        dense_cost=True:  "Q" (nx, nx),   "R" (3, 3)
        "k", "l", "d": (n_mass - 1, 3) per link and axis;   "m": (n_mass - 2,)
    initialised with the env's cost weights and the given (default nominal) model values.
    Entries not learned are fixed numbers, except the mass: if "m" is not learned it is the
    non-learnable parameter p["m"] (n_mass - 2,), so it can be changed per solve (e.g. a
    sweep over one ball's mass) without rebuilding. p["x_ref"] (nx,) defaults to the env's
    reference state (resting configuration of the TRUE chain).

    The paper's timing study is make_mpc(n_mass=n, N=40, dense_cost=True, learn=("Q", "R")):
    n_θ = nx² + 9. Extra keyword arguments go to mpc_core.MPC.
    """
    from mpc_core import MPC, ParametricOCP  # imported here: the env works without it

    chosen = _normalize_learn(learn)
    nx, nu = n_states(n_mass), 3
    n_links, n_free = n_mass - 1, n_mass - 2
    w_x, w_u = cost_weights(n_mass)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    theta: dict[str, ca.SX] = {}
    theta0: dict[str, np.ndarray] = {}
    p: dict[str, ca.SX] = {}
    p0: dict[str, np.ndarray] = {}

    def learnable_or_fixed(key: str, name: str, shape: tuple[int, ...], value: np.ndarray):
        """SX symbol registered in θ if `key` is learned, else the fixed value (DM)."""
        if key in chosen:
            theta[name] = ca.SX.sym(name, *shape)
            theta0[name] = np.asarray(value, dtype=float).reshape(shape)
            return theta[name]
        return ca.DM(np.asarray(value, dtype=float).reshape(shape if len(shape) == 2 else (-1, 1)))

    # Cost weights
    if dense_cost:
        Q = learnable_or_fixed("Q", "Q", (nx, nx), np.diag(w_x))
        R = learnable_or_fixed("R", "R", (nu, nu), np.diag(w_u))

        def quad(W: Any, v: ca.SX) -> ca.SX:
            return 0.5 * ca.bilin(W, v, v)
    else:
        Q = learnable_or_fixed("Q", "q_diag", (nx,), w_x)
        R = learnable_or_fixed("R", "r_diag", (nu,), w_u)

        def quad(W: Any, v: ca.SX) -> ca.SX:
            return 0.5 * ca.dot(W, v * v)

    # Model parameters
    k_par = learnable_or_fixed("k", "k", (n_links, 3), _link_array(k, n_links, "k"))
    l_par = learnable_or_fixed("l", "l", (n_links, 3), _link_array(l, n_links, "l"))
    d_par = learnable_or_fixed("d", "d", (n_links, 3), _link_array(d, n_links, "d"))
    m_value = np.broadcast_to(np.asarray(mass, dtype=float), (n_free,)).copy()
    if "m" in chosen:
        m_par = learnable_or_fixed("m", "m", (n_free,), m_value)
    else:
        p["m"], p0["m"] = ca.SX.sym("m", n_free), m_value
        m_par = p["m"]

    # Reference
    p["x_ref"] = ca.SX.sym("x_ref", nx)
    p0["x_ref"] = reference_state(n_mass) if x_ref is None else np.asarray(x_ref, float)
    if p0["x_ref"].shape != (nx,):
        raise ValueError(f"x_ref: expected shape ({nx},), got {p0['x_ref'].shape}")
    e = x - p["x_ref"]

    def ode(xx: ca.SX, uu: ca.SX) -> ca.SX:
        return chain_mass_ode(xx, uu, k_par, l_par, d_par, m_par, None, n_mass=n_mass)

    constraints: dict[str, Any] = {}
    if z_min is not None:
        z_free = ca.vertcat(*[x[3 * j + 2] for j in range(n_free)])
        constraints["h"] = z_min - z_free
        constraints["h_weight"] = np.full(n_free, float(h_weight))
        constraints["h_terminal"] = z_min - z_free

    ocp = ParametricOCP(
        x=x,
        u=u,
        theta=theta,
        dynamics=rk4(ode, x, u, DT_S, n_substeps),
        stage_cost=quad(Q, e) + quad(R, u),
        terminal_cost=terminal_scale * quad(Q, e),
        u_lb=np.full(nu, -U_MAX_M_PER_S),
        u_ub=np.full(nu, U_MAX_M_PER_S),
        N=N,
        gamma=gamma,
        p=p,
        **constraints,
    )
    if solver is None:
        solver = "ipopt" if z_min is not None else "auto"
    return MPC(ocp, theta0=theta0, solver=solver, p0=p0, **mpc_options)


def make_timing_study_mpc(n_mass: int, N: int = 40, **kwargs: Any):
    """The paper's sensitivity-timing setup: dense learnable Q (nx, nx) and R (3, 3)."""
    return make_mpc(N=N, n_mass=n_mass, dense_cost=True, learn=("Q", "R"), **kwargs)


# the RL scripts' defaults for this task (envs/__init__.py: TaskDefaults)
RL_DEFAULTS = TaskDefaults(
    learn=("k", "d"),  # the springs and dampers
    positive=("q_diag", "r_diag", "k", "l", "d", "m"),
    theta_lr=1e-3,  # relative steps of 0.1 % on the exp-parameterized θ
    # the θ guard: seeds 1-5 end at -0.1891 with it, -0.1896 without (docs/defaults.md#chain_mass)
    validation_episodes=5,
    total_timesteps=6000,  # the MPC actor needs about 4500 steps after actor_starts
    horizon=10,
    episode_length_option="max_episode_steps",
    q_learning=QLearningDefaults(horizon=20, learning_rate=0.1, learn=("Q", "R", "k", "l", "d")),
)
