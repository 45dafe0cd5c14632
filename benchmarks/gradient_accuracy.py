"""Closed-loop accuracy of the policy gradient ∂π/∂θ (mpc.policy_jacobian) against finite differences.

What it measures: for each task, a few hundred states that closed-loop training visits (the
task's MPC with the TD3 defaults of mpc_td3.py as the policy, Gaussian exploration noise of
mpc_td3's scale, clipped to the input bounds, warm-started with mpc.shift) plus states placed
on or within 1e-5..1e-4 of a relaxed state bound, the analytic ∂π/∂θ of the MPC under test
(built with each solver tolerance of --tols, solved warm-started as the actor solves) is
compared with central finite differences of π(θ) = u0*(s; θ) from a separate, tightly solved
reference MPC of the same task (IPOPT at 1e-14, no bound relaxation; see REF_TOLS).

Tasks
    linear_system     TD3 defaults (N = 10, θ = V0, b, f, A, B, sqp_hpipm: "auto"). The disturbance pushes
                      x_0 onto its bound x_0 ≥ 0 often; PROBE_FRACTION of the states are
                      closed-loop states with x_0 moved to an offset of BOUNDARY_OFFSETS from
                      the bound, and ISSUE_STATE (issue 8) is always included.
    chain_mass        TD3 defaults (n_mass = 3, N = 10, θ = k, d, sqp_hpipm); no state bound.
    chain_mass_floor  the same with the relaxed floor z ≥ CHAIN_Z_MIN_M on the free ball
                      (IPOPT, make_mpc's default with a floor). The nominal model's chain hangs
                      at z ≈ -0.184 m, so the floor is active along the prediction in about half
                      of the closed-loop states; PROBE_FRACTION of the states have the free ball
                      moved to z_min + an offset of BOUNDARY_OFFSETS (the stage-0 row of h).

Per state
    J_fd     central differences (π(θ + h_j e_j) − π(θ − h_j e_j)) / (2 h_j) of the reference,
             h_j = FD_REL_STEP · max(|θ_j|, 1). The truncation error h² π''' ≈ 1e-10 is
             negligible; the rounding error is ε/h with ε the error of the reference's u0.
             IPOPT at tol 1e-12 still left ε ≈ 1e-8 (FD errors ~1e-3) on chain_mass_floor
             states, at 1e-14 ε ≲ 1e-11 (FD errors ≲ 1e-6); 1e-14 fails to converge
             (Search_Direction_Becomes_Too_Small) on some states, so each state uses the
             tightest of REF_TOLS at which all 2 n_θ + 1 solves converge (CSV ref_tol). h is
             small enough that a constraint changing its activity within ±h (a kink) is rare.
    kink     the left and right one-sided differences disagree, ‖D⁺ − D⁻‖_max > KINK_REL_GAP ·
             scale: π is not differentiable there (or the reference is too noisy to tell); the
             state is skipped and counted. A kink at distance δ < h from θ biases the central
             difference by exactly ‖D⁺ − D⁻‖/2 against the one-sided derivative at θ, so with
             KINK_REL_GAP = 2 ERR_TARGET an undetected kink or reference noise adds at most
             ERR_TARGET to a state's error. Smooth states here have gaps h π'' / scale ≲ 5e-4.
    rel_err  ‖J_analytic − J_fd‖_max / scale, scale = max(‖J_fd‖_max, ERR_FLOOR) (input units
             per θ unit; the floor keeps states with a (nearly) zero gradient, e.g. u0 at an
             input bound, from dividing by FD noise).
    silent zero  J_analytic is all zero while ‖J_fd‖_max > SILENT_ZERO_FD_MIN.
    failed   the solve under test failed (CSV status solve_failed), a reference solve did not
             converge at any of REF_TOLS (ref_failed), or the two found different local solutions
             (‖Δu0‖_max > U0_MISMATCH_MAX, mismatch); skipped, counted. Smaller differences of
             u0 (the inexactness of a solve at tol) are part of what is measured: the gradient
             is evaluated at the solution the scripts would get.
If the MPC has a `degenerate_gradients` counter (mpc_core, issue 8), the number of policy
Jacobians that incremented it is reported per task and tolerance ("-" when it does not exist).

Output: one CSV row per (task, tol, state) with the raw numbers (--out) and a table per task
and tolerance: states, kinks skipped, failed, silent zeros, degenerate, median / p99 / max
relative error over the evaluated states (silent zeros included, with error 1), how many
exceed ERR_TARGET, the largest ‖u0_test − u0_ref‖_max, and how many evaluated states needed a
reference looser than the tightest of REF_TOLS (ref>min).

    python benchmarks/gradient_accuracy.py                       # 3 tasks × 300 states, ~5 min
    python benchmarks/gradient_accuracy.py --tasks linear_system --n-states 50
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import write_csv as write_rows  # noqa: E402
import envs  # noqa: E402
import mpc_td3  # noqa: E402  (the TD3 defaults: tolerance, noise; the tasks' defaults: envs.rl_defaults)
from envs import chain_mass, linear_system  # noqa: E402

# ---- constants ---------------------------------------------------------------------------------
TASKS = ("linear_system", "chain_mass", "chain_mass_floor")
TOLS = (1e-6, 1e-8)  # solver tolerances of the MPC under test (mpc_td3's default is 1e-6)
REF_TOLS = (1e-14, 1e-13, 1e-12)  # IPOPT tolerances of the FD reference, tried tightest first per state
REF_MAX_ITER = 1000  # iteration limit of the reference solves
FD_REL_STEP = 1e-5  # h_j = FD_REL_STEP · max(|θ_j|, 1) [θ units]
ERR_TARGET = 1e-3  # issue 8's target for the p99 relative error; the table counts states above it
KINK_REL_GAP = 2 * ERR_TARGET  # ‖D⁺ − D⁻‖_max above this fraction of the scale: a kink (skipped)
ERR_FLOOR = 1e-3  # floor of the relative error's denominator [input units / θ unit]
SILENT_ZERO_FD_MIN = 1e-6  # ‖J_fd‖_max above which an all-zero analytic Jacobian is a silent zero
U0_MISMATCH_MAX = 1e-2  # ‖u0_test − u0_ref‖_max above this: different local solutions (skipped) [input units]
ACTIVE_TOL = 1e-6  # a state-constraint row within this of its bound counts as active [state units]
PROBE_FRACTION = 0.2  # share of the states moved onto/near a state bound (tasks with one)
BOUNDARY_OFFSETS = (0.0, 1e-5, -1e-5, 3e-5, 1e-4, -1e-4)  # probe distance from the bound [state units]
CHAIN_Z_MIN_M = -0.182  # floor of chain_mass_floor's free ball [m] (floor active in ~half the states)
ISSUE_STATE = np.array([1e-5, -0.1])  # linear_system: issue 8's state (FD ∂π/∂b_0 = −32.05 at N = 20)
COLUMNS = ("task", "tol", "index", "source", "state", "stage0_margin", "active_stages", "u0_at_bound",
           "status", "iterations", "ref_tol", "u0_diff", "fd_norm", "analytic_norm", "abs_err", "rel_err", "kink_gap",
           "silent_zero", "degenerate", "worst_theta")
SUMMARY_COLUMNS = ("task", "tol", "states", "kinks", "failed", "evaluated", "silent_zeros", "degenerate",
                   "median_rel_err", "p99_rel_err", "max_rel_err", "above_target", "max_u0_diff", "loose_refs")

_TD3 = mpc_td3.Args()


@dataclasses.dataclass
class Args:
    tasks: tuple[str, ...] = TASKS
    """tasks to benchmark (linear_system, chain_mass, chain_mass_floor)"""
    n_states: int = 300
    """states per task (closed-loop states, probes near state bounds included)"""
    tols: tuple[float, ...] = TOLS
    """solver tolerances of the MPC under test"""
    horizon: int | None = None
    """MPC horizon N (None: mpc_td3.py's default, the task's envs.rl_defaults(task).horizon)"""
    ref_tols: tuple[float, ...] = REF_TOLS
    """IPOPT tolerances of the finite-difference reference (per state the tightest at which every FD solve
    converges is used)"""
    seed: int = 0
    """seed of the env, the exploration noise and the choice of probe states"""
    out: str = "benchmarks/results/gradient_accuracy.csv"
    """CSV output, one row per (task, tol, state) ("" for none)"""


# ---- tasks -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Task:
    """A task of the benchmark: env, MPC options and its state constraints.

    margins(x) gives each state-constraint row's distance to its bound (positive = inside,
    state units) for a state x; probe(s, offset) moves s onto the bound plus offset.
    """

    name: str
    env: str
    env_kwargs: dict
    mpc_kwargs: dict
    margins: Callable[[np.ndarray], np.ndarray] | None = None
    probe: Callable[[np.ndarray, float], np.ndarray] | None = None
    fixed_states: tuple[np.ndarray, ...] = ()


def _linear_margins(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x - linear_system.S_LB, linear_system.S_UB - x])


def _linear_probe(s: np.ndarray, offset: float) -> np.ndarray:
    return np.array([linear_system.S_LB[0] + offset, s[1]])


def _chain_free_z(x: np.ndarray, n_mass: int) -> np.ndarray:
    return chain_mass.positions(x, n_mass)[:-1, 2]


def _chain_probe(s: np.ndarray, offset: float, n_mass: int) -> np.ndarray:
    """s with every free ball's height moved to CHAIN_Z_MIN_M + offset."""
    out = s.copy()
    for j in range(n_mass - 2):
        out[3 * j + 2] = CHAIN_Z_MIN_M + offset
    return out


def make_task(name: str) -> Task:
    """The benchmark's task `name` with mpc_td3.py's default MPC settings."""
    n_mass = chain_mass.N_MASS_DEFAULT
    if name == "linear_system":
        return Task(name, "linear_system", {}, {}, _linear_margins, _linear_probe, (ISSUE_STATE,))
    if name == "chain_mass":
        return Task(name, "chain_mass", {"n_mass": n_mass}, {"n_mass": n_mass})
    if name == "chain_mass_floor":
        floor = {"n_mass": n_mass, "z_min": CHAIN_Z_MIN_M}
        return Task(name, "chain_mass", floor, floor,
                    lambda x: _chain_free_z(x, n_mass) - CHAIN_Z_MIN_M,
                    lambda s, offset: _chain_probe(s, offset, n_mass))
    raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")


def make_mpc(task: Task, horizon: int, tol: float, reference: bool = False) -> Any:
    """The task's MPC with mpc_td3.py's defaults at `tol`; reference: IPOPT at `tol`, exact bounds."""
    task_defaults = envs.rl_defaults(task.env)
    learn = task_defaults.learn
    kwargs: dict[str, Any] = dict(task.mpc_kwargs)
    if reference:
        kwargs.update(solver="ipopt", tol=tol, max_iter=REF_MAX_ITER, fallback=False,
                      solver_options={"ipopt.bound_relax_factor": 0.0, "ipopt.acceptable_iter": 0})
    else:
        kwargs.update(tol=tol, max_iter=_TD3.mpc_max_iter)
        if task_defaults.solver is not None:
            kwargs["solver"] = task_defaults.solver
    return envs.make_mpc(task.env, N=horizon, learn=learn, **kwargs)


# ---- states ----------------------------------------------------------------------------------


@dataclasses.dataclass
class State:
    """A benchmark state, the warm start the actor would use there, and where it came from."""

    s: np.ndarray
    warm_start: Any  # Solution or None
    source: str  # closed_loop, probe_<offset>, issue_state


def closed_loop_states(task: Task, mpc: Any, n: int, rng: np.random.Generator, seed: int) -> list[State]:
    """n consecutive states of the true env under the MPC plus exploration noise (mpc_td3's scale)."""
    env = envs.make_env(task.env, **task.env_kwargs)
    low, high = env.action_space.low, env.action_space.high
    noise_std = _TD3.exploration_noise * (high - low) / 2.0
    s, _ = env.reset(seed=seed)
    warm, states = None, []
    while len(states) < n:
        states.append(State(s.copy(), warm, "closed_loop"))
        sol = mpc.solve(s, warm_start=warm)
        action = np.clip(sol.u0 + rng.normal(0.0, noise_std), low, high)
        s, _, terminated, truncated, _ = env.step(action)
        warm = mpc.shift(sol)
        if terminated or truncated:
            s, _ = env.reset()
            warm = None
    return states


def benchmark_states(task: Task, mpc: Any, n: int, rng: np.random.Generator, seed: int) -> list[State]:
    """n states: the task's fixed states, probes near its state bound, the rest closed loop."""
    fixed = [State(np.asarray(s, float), None, "issue_state") for s in task.fixed_states][:n]
    n_probe = int(round(PROBE_FRACTION * n)) if task.probe is not None else 0
    n_probe = min(n_probe, n - len(fixed))
    loop = closed_loop_states(task, mpc, n - len(fixed), rng, seed)
    picks = rng.choice(len(loop), size=n_probe, replace=False) if n_probe else []
    for i, k in enumerate(sorted(picks)):
        offset = BOUNDARY_OFFSETS[i % len(BOUNDARY_OFFSETS)]
        loop[k] = State(task.probe(loop[k].s, offset), loop[k].warm_start, f"probe_{offset:+.0e}")
    return fixed + loop


# ---- finite differences ------------------------------------------------------------------------


@dataclasses.dataclass
class FiniteDifferences:
    """Central and one-sided differences of π(θ) = u0*(s; θ), each (nu, n_theta); NaN if not ok."""

    ok: bool  # every reference solve converged (IPOPT Solve_Succeeded at tol)
    tol: float  # IPOPT tolerance of the reference solves
    u0: np.ndarray
    central: np.ndarray
    left: np.ndarray
    right: np.ndarray
    solution: Any  # the unperturbed reference Solution


def fd_steps(theta: np.ndarray) -> np.ndarray:
    """h_j = FD_REL_STEP · max(|θ_j|, 1) [θ units]."""
    return FD_REL_STEP * np.maximum(np.abs(theta), 1.0)


def _converged(sol: Any) -> bool:
    return bool(sol.success) and sol.status == "Solve_Succeeded"


def finite_differences(mpc_ref: Any, s: np.ndarray, theta: np.ndarray, warm_start: Any = None) -> FiniteDifferences:
    """Central and one-sided differences of π(θ) with one tight reference MPC.

    The unperturbed problem is solved from `warm_start` (or cold), each perturbed one
    warm-started from that solution. Stops at the first solve that does not converge (ok False).
    """
    nan = np.full((mpc_ref.nu, theta.size), np.nan)
    center = mpc_ref.solve(s, theta=theta, warm_start=warm_start)
    failed = FiniteDifferences(False, mpc_ref.tol, center.u0, nan, nan, nan, center)
    if not _converged(center):
        return failed
    steps = fd_steps(theta)
    plus, minus = nan.copy(), nan.copy()
    for j, h in enumerate(steps):
        for sign, out in ((1.0, plus), (-1.0, minus)):
            th = theta.copy()
            th[j] += sign * h
            sol = mpc_ref.solve(s, theta=th, warm_start=center)
            if not _converged(sol):
                return failed
            out[:, j] = sol.u0
    u0 = center.u0[:, None]
    return FiniteDifferences(ok=True, tol=mpc_ref.tol, u0=center.u0, central=(plus - minus) / (2 * steps),
                             left=(u0 - minus) / steps, right=(plus - u0) / steps, solution=center)


def reference_differences(refs: Sequence[Any], s: np.ndarray, warm_start: Any = None) -> FiniteDifferences:
    """Finite differences with the tightest reference MPC (refs: tightest first) whose solves all converge."""
    for mpc_ref in refs:
        fd = finite_differences(mpc_ref, s, mpc_ref.theta, warm_start)
        if fd.ok:
            break
    return fd


# ---- comparison --------------------------------------------------------------------------------


def compare(analytic: np.ndarray, fd: FiniteDifferences) -> dict[str, float | bool | int]:
    """Error numbers of one analytic Jacobian against the finite differences (see module docstring)."""
    fd_norm = float(np.max(np.abs(fd.central), initial=0.0))
    scale = max(fd_norm, ERR_FLOOR)
    diff = np.abs(analytic - fd.central)
    return {
        "fd_norm": fd_norm,
        "analytic_norm": float(np.max(np.abs(analytic), initial=0.0)),
        "abs_err": float(diff.max(initial=0.0)),
        "rel_err": float(diff.max(initial=0.0)) / scale,
        "kink_gap": float(np.max(np.abs(fd.right - fd.left), initial=0.0)) / scale,
        "silent_zero": bool(not np.any(analytic) and fd_norm > SILENT_ZERO_FD_MIN),
        "worst": int(np.argmax(diff.max(axis=0))) if diff.size else -1,
    }


def constraint_info(task: Task, mpc: Any, sol: Any) -> dict[str, Any]:
    """Stage-0 distance to the state bound, stages with an active state constraint, u0 at a bound."""
    lb, ub = mpc.ocp.u_lb, mpc.ocp.u_ub
    u0_at_bound = int(np.sum((sol.u0 - lb < ACTIVE_TOL) | (ub - sol.u0 < ACTIVE_TOL)))
    if task.margins is None:
        return {"stage0_margin": "", "active_stages": 0, "u0_at_bound": u0_at_bound}
    margins = np.array([task.margins(x) for x in sol.x])  # (N+1, rows)
    return {"stage0_margin": float(margins[0].min()), "active_stages": int(np.sum(margins.min(axis=1) < ACTIVE_TOL)),
            "u0_at_bound": u0_at_bound}


def evaluate_state(task: Task, mpc: Any, fd: FiniteDifferences, state: State) -> dict[str, Any]:
    """Solve at `state` with the MPC under test, differentiate, compare with the reference."""
    sol = mpc.solve(state.s, warm_start=state.warm_start)
    counter = getattr(mpc, "degenerate_gradients", None)
    analytic = mpc.policy_jacobian(sol)
    after = getattr(mpc, "degenerate_gradients", None)
    row: dict[str, Any] = {"iterations": sol.iterations, "ref_tol": fd.tol, "u0_diff": float(np.max(np.abs(sol.u0 - fd.u0))),
                           "degenerate": "" if counter is None else int(after - counter),
                           **constraint_info(task, mpc, fd.solution), **compare(analytic, fd)}
    row["worst_theta"] = mpc.theta_names[row.pop("worst")] if row["worst"] >= 0 else ""
    if not sol.success:
        row["status"] = "solve_failed"
    elif not fd.ok:
        row["status"] = "ref_failed"
    elif row["u0_diff"] > U0_MISMATCH_MAX:
        row["status"] = "mismatch"
    elif row["kink_gap"] > KINK_REL_GAP:
        row["status"] = "kink"
    else:
        row["status"] = "ok"
    return row


def benchmark_task(name: str, args: Args) -> list[dict[str, Any]]:
    """Per-state rows of one task for every tolerance of args.tols."""
    task = make_task(name)
    rng = np.random.default_rng([args.seed, TASKS.index(name)])  # a task's states do not depend on --tasks
    horizon = args.horizon or envs.rl_defaults(task.env).horizon
    mpc_loop = make_mpc(task, horizon, _TD3.mpc_tol)
    refs = [make_mpc(task, horizon, tol, reference=True) for tol in sorted(args.ref_tols)]
    mpcs = {tol: make_mpc(task, horizon, tol) for tol in args.tols}
    states = benchmark_states(task, mpc_loop, args.n_states, rng, args.seed)
    rows = []
    for index, state in enumerate(states):
        fd = reference_differences(refs, state.s, state.warm_start)
        for tol, mpc in mpcs.items():
            row = evaluate_state(task, mpc, fd, state)
            rows.append({"task": name, "tol": tol, "index": index, "source": state.source,
                         "state": " ".join(f"{v:.10g}" for v in state.s), **row})
    return rows


# ---- summary and output --------------------------------------------------------------------------


def summarize(rows: Sequence[dict[str, Any]], tightest: float = min(REF_TOLS)) -> list[dict[str, Any]]:
    """One summary row per (task, tol), in order of appearance; tightest: the tightest reference tolerance."""
    keys = list(dict.fromkeys((r["task"], r["tol"]) for r in rows))
    out = []
    for task, tol in keys:
        group = [r for r in rows if r["task"] == task and r["tol"] == tol]
        ok = [r for r in group if r["status"] == "ok"]
        err = np.array([r["rel_err"] for r in ok])
        degenerate = [r["degenerate"] for r in group if r["degenerate"] != ""]
        out.append({
            "task": task, "tol": tol, "states": len(group),
            "kinks": sum(r["status"] == "kink" for r in group),
            "failed": sum(r["status"] not in ("ok", "kink") for r in group),
            "evaluated": len(ok),
            "silent_zeros": sum(bool(r["silent_zero"]) for r in ok),
            "degenerate": sum(degenerate) if degenerate else "-",
            "median_rel_err": float(np.median(err)) if err.size else float("nan"),
            "p99_rel_err": float(np.percentile(err, 99)) if err.size else float("nan"),
            "max_rel_err": float(err.max()) if err.size else float("nan"),
            "above_target": int(np.sum(err > ERR_TARGET)),
            "max_u0_diff": max((r["u0_diff"] for r in ok), default=float("nan")),
            "loose_refs": sum(r["ref_tol"] > tightest for r in ok),
        })
    return out


def _fmt(value: Any) -> str:
    return f"{value:.2e}" if isinstance(value, float) else str(value)


def print_table(summary: Sequence[dict[str, Any]]) -> None:
    header = ("task", "tol", "states", "kinks", "failed", "silent_0", "degen", "median", "p99", "max",
              f">{ERR_TARGET:g}", "max|Δu0|", "ref>min")
    keys = SUMMARY_COLUMNS[:5] + SUMMARY_COLUMNS[6:]
    table = [header] + [tuple(_fmt(r[k]) for k in keys) for r in summary]
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        print("  ".join(cell.rjust(w) if i else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths))))


def write_csv(rows: Sequence[dict[str, Any]], path: str) -> None:
    print(f"wrote {write_rows(path, COLUMNS, rows, '.6g')}")


def main(args: Args) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Run the benchmark; returns (per-state rows, summary rows)."""
    t_start = time.time()
    rows: list[dict[str, Any]] = []
    for name in args.tasks:
        rows += benchmark_task(name, args)
        print(f"{name}: {args.n_states} states done ({time.time() - t_start:.0f} s)", flush=True)
    summary = summarize(rows, min(args.ref_tols))
    print(f"\nrelative error ‖J − J_fd‖_max / max(‖J_fd‖_max, {ERR_FLOOR:g}), N = {args.horizon or 'mpc_td3.py default'}, "
          f"reference IPOPT tol {min(args.ref_tols):g}..{max(args.ref_tols):g}, h = {FD_REL_STEP:g}·max(|θ|, 1)")
    print_table(summary)
    if args.out:
        write_csv(rows, args.out)
    print(f"elapsed {time.time() - t_start:.0f} s")
    return rows, summary


if __name__ == "__main__":
    main(tyro.cli(Args))
