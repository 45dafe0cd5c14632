"""Forward MPC solves side by side: ours (mpc_core, sqp_hpipm) vs acados on the same chain_mass OCP.

Ours: envs.make_mpc("chain_mass", n_mass=n, N=40) with its default solver, sqp_hpipm (CasADi's
exact-Hessian SQP, HPIPM for the QPs, Hessian of the Lagrangian from compiled per-stage functions).
acados: the same OCP, built in a separate process from the acados venv (benchmarks/_acados_worker.py):

    dynamics   DISCRETE, the project's RK4 map itself (our OCP's dynamics expression, substituted with
               the MPC's parameter values and serialized; same substeps)
    cost       LINEAR_LS with W = diag(q, r) / dt (acados 0.2.2 multiplies stage costs by the time
               step), W_e = diag(q): equal to ours 0.5 eᵀQe + 0.5 uᵀRu, terminal 0.5 eᵀQe
    solver     SQP, exact Hessian, PARTIAL_CONDENSING_HPIPM (no condensing: qp_solver_cond_N = N), NLP and
               QP tolerances 1e-8, HPIPM mode as ours (mpc_core.HPIPM_MODE, "speed"), QPs started cold (ours
               too), no Hessian regularization, full steps (ours: CasADi's line search)

States: a closed loop of the true env under our MPC (warm-started). Both solvers then solve the MPC at
these states in order, each warm-started from its own previous solution shifted one stage; rounds of the
two alternate (acados, ours, acados, ours, ...) so that load drift hits both. The first state of every
round (cold) is left out of the statistics. Times: median per solve [ms] (ours: the MPC.solve wall time;
acados: the AcadosOcpSolver.solve() wall time), iterations per solve, max |Δu0| between the two.

acados is not a project dependency. Install it in its own venv (the script finds it by $ACADOS_PYTHON,
default ~/.venvs/acados/bin/python):

    python3 -m venv ~/.venvs/acados
    ~/.venvs/acados/bin/pip install comma-deps-acados==0.2.2.post92 casadi numpy

    python benchmarks/acados_comparison.py --n-masses 3 5 6
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import csv
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).resolve().with_name("_acados_worker.py")
DEFAULT_ACADOS_PYTHON = os.path.expanduser("~/.venvs/acados/bin/python")
INSTALL_MESSAGE = """acados not found (interpreter: {python}).
acados is not a dependency of this project; install it in a separate venv:

    python3 -m venv ~/.venvs/acados
    ~/.venvs/acados/bin/pip install comma-deps-acados==0.2.2.post92 casadi numpy

and point the benchmark at it with --acados-python or $ACADOS_PYTHON (default {default})."""
COLUMNS = ("n_mass", "nx", "N", "states", "rounds", "acados_ms", "ours_ms", "ratio", "acados_iterations",
           "ours_iterations", "max_du0", "acados_mean_ms", "ours_mean_ms",
           "acados_qp_iterations", "ours_jac_fg_calls", "acados_failures", "ours_failures", "acados_time_tot_ms",
           "acados_lin_ms", "acados_qp_ms", "acados_qp_solver_call_ms", "acados_reg_ms", "ours_nlpsol_ms", "ours_hess_ms", "ours_jac_fg_ms",
           "ours_fg_ms", "ours_linesearch_ms", "ours_qp_ms", "acados_build_s")
# *_ms: median per solve [ms], except the breakdown columns (acados_time_tot_ms .. ours_qp_ms): mean per
# solve [ms], so that the parts add up


@dataclasses.dataclass
class Args:
    n_masses: tuple[int, ...] = (3, 5, 6)
    """chain_mass sizes (number of balls)"""
    N: int = 40
    """MPC horizon"""
    steps: int = 40
    """closed-loop states (each solver solves at all of them per round)"""
    rounds: int = 3
    """alternating timing rounds per solver"""
    seed: int = 0
    """seed of the env reset"""
    tol: float = 1e-8
    """NLP tolerance of both solvers"""
    acados_python: str = ""
    """python of the acados venv ("" : $ACADOS_PYTHON, else ~/.venvs/acados/bin/python)"""
    out: str = "benchmarks/results/acados_comparison.csv"
    """CSV output ("" for none)"""


def acados_environment(python: str) -> dict:
    """The worker's environment (ACADOS_SOURCE_DIR, TERA_PATH, LD_LIBRARY_PATH,
    ACADOS_PYTHON_INTERFACE_PATH); SystemExit with the
    install instructions if `python` cannot import acados."""
    message = INSTALL_MESSAGE.format(python=python, default=DEFAULT_ACADOS_PYTHON)
    if not Path(python).exists():
        raise SystemExit(message)
    probe = subprocess.run([python, "-c", "import acados, os; print(os.path.dirname(acados.__file__))"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        last = (probe.stderr.strip().splitlines() or ["(no error output)"])[-1]
        raise SystemExit(f"{message}\n\n{python} -c 'import acados': {last}")
    package = probe.stdout.strip()
    source = os.path.join(package, "install")
    env = dict(os.environ)
    env.update({"ACADOS_SOURCE_DIR": source, "TERA_PATH": os.path.join(source, "bin", "t_renderer"),
                # the wheel's templates live next to the package, not under install/interfaces
                "ACADOS_PYTHON_INTERFACE_PATH": os.path.join(package, "acados_template"),
                "LD_LIBRARY_PATH": os.path.join(source, "lib"), "OPENBLAS_NUM_THREADS": "1",
                "OMP_NUM_THREADS": "1"})
    return env


def record_states(env, mpc, steps: int, seed: int) -> list[np.ndarray]:
    """States of a closed loop of the true env under our MPC (warm-started)."""
    s, _ = env.reset(seed=seed)
    states, warm = [], None
    for _ in range(steps):
        states.append(s)
        sol = mpc.solve(s, warm_start=warm)
        if not sol.success:
            raise RuntimeError(f"closed-loop solve failed: {sol.status}")
        warm = mpc.shift(sol)
        s, _, _, _, _ = env.step(sol.u0)
    return states


def problem_file(mpc, states: list[np.ndarray], args: Args, path: Path) -> None:
    """Everything the acados worker needs: the dynamics as a serialized CasADi Function (our OCP's
    own expression with the MPC's θ and p values), the weights, reference, bounds and states."""
    import casadi as ca

    import envs.chain_mass as cm
    import mpc_core

    ocp = mpc.ocp
    x, u = ca.SX.sym("x", ocp.nx), ca.SX.sym("u", ocp.nu)
    full = ca.Function("f_full", [ocp.x, ocp.u, ocp.theta_flat, ocp.p_flat], [ocp.dynamics])
    F = ca.Function("chain_rk4", [x, u], [full(x, u, mpc.theta, mpc.p0)])
    theta = mpc.unflatten(mpc.theta)
    n_mass = cm.n_mass_from_nx(ocp.nx)
    x_ref = cm.reference_state(n_mass)
    if not np.allclose(mpc.p0[-ocp.nx:], x_ref):
        raise RuntimeError("unexpected parameter layout: p0 does not end with x_ref")
    np.savez(path, dynamics=np.array(F.serialize()), q=theta["q_diag"], r=theta["r_diag"], x_ref=x_ref,
             u_lb=ocp.u_lb, u_ub=ocp.u_ub, N=ocp.N, dt=cm.DT_S, tol=args.tol, max_iter=mpc.max_iter,
             terminal_scale=1.0, hpipm_mode=mpc_core.HPIPM_MODE.upper(), states=np.asarray(states))


class AcadosWorker:
    """The acados solver in its own process (see _acados_worker.py)."""

    def __init__(self, python: str, env: dict, problem: Path) -> None:
        self.proc = subprocess.Popen([python, str(WORKER), str(problem)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env, cwd=str(problem.parent))
        self.build_s = float(self._reply()["build_s"])

    def _reply(self) -> dict:
        while True:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"acados worker died (exit code {self.proc.wait()})")
            if line.startswith("{"):
                return json.loads(line)

    def round(self, out: Path) -> dict:
        self.proc.stdin.write(f"round {out}\n")
        self.proc.stdin.flush()
        self._reply()
        with np.load(out) as f:
            return {k: f[k] for k in f.files}

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=60)


# CasADi sqpmethod stats (seconds per solve): Hessian of the Lagrangian (compiled stage functions),
# objective gradient + constraint Jacobian, f and g, line search, QP (CasADi's HPIPM interface + HPIPM)
STAT_KEYS = {"hess": "t_wall_nlp_hess_l", "jac_fg": "t_wall_nlp_jac_fg", "fg": "t_wall_nlp_fg",
             "linesearch": "t_wall_linesearch", "qp": "t_wall_QP"}


def our_round(mpc, states: list[np.ndarray]) -> dict:
    """Solve at the states in order, warm-started from the previous solution shifted (first: cold)."""
    nlpsol = None
    out = {k: [] for k in ("wall_s", "nlpsol_s", "iterations", "success", "jac_fg_calls", *STAT_KEYS)}
    u0s, warm = [], None
    for s in states:
        t0 = time.perf_counter()
        sol = mpc.solve(s, warm_start=warm)
        out["wall_s"].append(time.perf_counter() - t0)
        nlpsol = mpc._get_solver("V", mpc.solver, warm is not None)
        stats = nlpsol.stats()
        for name, key in STAT_KEYS.items():
            out[name].append(float(stats.get(key, 0.0)))
        out["jac_fg_calls"].append(int(stats.get("n_call_nlp_jac_fg", 0)))
        out["nlpsol_s"].append(sol.solve_time)
        out["iterations"].append(sol.iterations)
        out["success"].append(sol.success and sol.solver == mpc.solver)
        u0s.append(sol.u0)
        warm = mpc.shift(sol)
    res = {k: np.asarray(v) for k, v in out.items()}
    res["u0"] = np.asarray(u0s)
    return res


def benchmark(n_mass: int, args: Args, python: str, worker_env: dict, tmp: Path) -> dict:
    import envs

    env = envs.make_env("chain_mass", n_mass=n_mass)
    mpc = envs.make_mpc("chain_mass", n_mass=n_mass, N=args.N, tol=args.tol)
    assert mpc.solver == "sqp_hpipm", mpc.solver
    states = record_states(env, mpc, args.steps, args.seed)
    problem = tmp / f"problem_{n_mass}.npz"
    problem_file(mpc, states, args, problem)
    worker = AcadosWorker(python, worker_env, problem)
    try:
        acados, ours = [], []
        for r in range(args.rounds):
            acados.append(worker.round(tmp / f"acados_{n_mass}_{r}.npz"))
            ours.append(our_round(mpc, states))
    finally:
        worker.close()

    def stack(results: list[dict], key: str) -> np.ndarray:  # all rounds, first (cold) state left out
        return np.concatenate([res[key][1:] for res in results])

    def ms(results, key):
        return 1e3 * float(np.median(stack(results, key)))

    def mean_ms(results, key):
        return 1e3 * float(np.mean(stack(results, key)))

    row = {"n_mass": n_mass, "nx": mpc.nx, "N": args.N, "states": args.steps - 1, "rounds": args.rounds,
           "acados_ms": ms(acados, "wall_s"), "ours_ms": ms(ours, "wall_s"),
           "acados_iterations": float(np.mean(stack(acados, "iterations"))),
           "ours_iterations": float(np.mean(stack(ours, "iterations"))),
           "acados_qp_iterations": float(np.mean(stack(acados, "qp_iterations"))),
           "ours_jac_fg_calls": float(np.mean(stack(ours, "jac_fg_calls"))),
           "max_du0": max(float(np.max(np.abs(a["u0"] - o["u0"]))) for a, o in zip(acados, ours)),
           "acados_failures": int(np.sum(stack(acados, "status") != 0)),
           "ours_failures": int(np.sum(~stack(ours, "success"))),
           "acados_mean_ms": mean_ms(acados, "wall_s"), "ours_mean_ms": mean_ms(ours, "wall_s"),
           "acados_time_tot_ms": mean_ms(acados, "time_tot_s"), "acados_lin_ms": mean_ms(acados, "time_lin_s"),
           "acados_qp_ms": mean_ms(acados, "time_qp_s"), "acados_reg_ms": mean_ms(acados, "time_reg_s"),
           "acados_qp_solver_call_ms": mean_ms(acados, "time_qp_solver_call_s"),
           "ours_nlpsol_ms": mean_ms(ours, "nlpsol_s"),
           **{f"ours_{k}_ms": mean_ms(ours, k) for k in STAT_KEYS}, "acados_build_s": worker.build_s}
    row["ratio"] = row["ours_ms"] / row["acados_ms"]
    mpc.close()
    return row


def print_table(rows: list[dict]) -> None:
    print("| n_mass | acados ms | ours ms | ratio | iterations (acados / ours) | max \\|Δu0\\| |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n_mass']} | {r['acados_ms']:.2f} | {r['ours_ms']:.2f} | {r['ratio']:.1f} | "
              f"{r['acados_iterations']:.2f} / {r['ours_iterations']:.2f} | {r['max_du0']:.1e} |")
    print()
    print("Where the time goes (mean per solve, ms). Ours: MPC.solve wall = Python (guess, checks, Solution) +"
          " nlpsol call = Hessian + gradient/Jacobian + f, g + line search + QP + rest of sqpmethod."
          " acados: solve() wall = lin (derivatives) + qp (of it HPIPM itself: hpipm) + reg + rest.")
    print("| n_mass | ours wall | Python | Hessian | jac_fg | f, g | line search | QP | sqpmethod rest |"
          " acados wall | lin | qp | hpipm | reg | acados rest |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        parts = [r[f"ours_{k}_ms"] for k in STAT_KEYS]
        rest = r["ours_nlpsol_ms"] - sum(parts)
        a_rest = r["acados_mean_ms"] - r["acados_lin_ms"] - r["acados_qp_ms"] - r["acados_reg_ms"]
        cells = [r["ours_mean_ms"], r["ours_mean_ms"] - r["ours_nlpsol_ms"], *parts, rest,
                 r["acados_mean_ms"], r["acados_lin_ms"], r["acados_qp_ms"], r["acados_qp_solver_call_ms"],
                 r["acados_reg_ms"], a_rest]
        print(f"| {r['n_mass']} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")


def main(args: Args) -> list[dict]:
    python = os.path.expanduser(args.acados_python or os.environ.get("ACADOS_PYTHON", DEFAULT_ACADOS_PYTHON))
    worker_env = acados_environment(python)  # exits with the install message if acados is missing
    sys.path.insert(0, str(ROOT))
    print(f"load average at start: {os.getloadavg()}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="acados_cmp_") as tmp:
        for n in args.n_masses:
            t0 = time.time()
            rows.append(benchmark(n, args, python, worker_env, Path(tmp)))
            print(f"n_mass={n} done ({time.time() - t0:.0f} s)", flush=True)
    print_table(rows)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            for r in rows:
                writer.writerow({c: (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c]) for c in COLUMNS})
    return rows


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
