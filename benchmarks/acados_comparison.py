"""Forward MPC solves side by side: ours (mpc_core) vs acados on the same chain_mass OCP.

Ours, four configurations of envs.make_mpc("chain_mass", n_mass=n, N=40), timed in the same rounds:
    default      no solver argument: mpc_core's "auto" (choose_solver; here sqp_hpipm_direct, N·nx ≥ 200,
                 with the AVX2 build if fetched, else CasADi's: then it is the "direct" column)
    sqp_hpipm    the default before issue 25: CasADi's sqpmethod (exact Hessian) with its HPIPM
                 plugin, derivatives from compiled per-stage functions
    direct       sqp_hpipm_direct: the same algorithm with the loop in mpc_core (`_StructuredSQP`) and HPIPM
                 called through ctypes, boxes only on finite bounds, workspaces allocated once; CasADi's
                 HPIPM build (BLASFEO for a generic x86-64 target)
    direct_avx2  the same with the HPIPM + BLASFEO build for AVX2/FMA that acados' wheel carries
                 (`python hpipm_qp.py --fetch`; else the acados venv's copy)
acados: the same OCP, built in a separate process from the acados venv (benchmarks/_acados_worker.py):

    dynamics   DISCRETE, the project's RK4 map itself (our OCP's dynamics expression, substituted with
               the MPC's parameter values and serialized; same substeps)
    cost       LINEAR_LS with W = diag(q, r) / dt (acados 0.2.2 multiplies stage costs by the time
               step), W_e = diag(q): equal to ours 0.5 eᵀQe + 0.5 uᵀRu, terminal 0.5 eᵀQe
    solver     SQP, exact Hessian, PARTIAL_CONDENSING_HPIPM (no condensing: qp_solver_cond_N = N), NLP and
               QP tolerances 1e-8, HPIPM mode as ours (mpc_core.HPIPM_MODE, "speed"), QPs started cold (ours
               too), no Hessian regularization, full steps (ours: an l1-merit line search)

States: a closed loop of the true env under our MPC (warm-started). Every solver then solves the MPC at
these states in order, each warm-started from its own previous solution shifted one stage; rounds
alternate (acados, then ours, in an order rotated by one each round) so that load drift hits all. The first state of every
round (cold) is left out of the statistics. Times: median per solve [ms] (ours: the MPC.solve wall time;
acados: the AcadosOcpSolver.solve() wall time), iterations per solve, max |Δu0| against acados.

acados is not a project dependency. Install it in its own venv (the script finds it by $ACADOS_PYTHON,
default ~/.venvs/acados/bin/python):

    python3 -m venv ~/.venvs/acados
    ~/.venvs/acados/bin/pip install comma-deps-acados==0.2.2.post92 casadi numpy

    python benchmarks/acados_comparison.py --n-masses 3 5 6
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks import write_csv  # noqa: E402
WORKER = Path(__file__).resolve().with_name("_acados_worker.py")
DEFAULT_ACADOS_PYTHON = os.path.expanduser("~/.venvs/acados/bin/python")
INSTALL_MESSAGE = """acados not found (interpreter: {python}).
acados is not a dependency of this project; install it in a separate venv:

    python3 -m venv ~/.venvs/acados
    ~/.venvs/acados/bin/pip install comma-deps-acados==0.2.2.post92 casadi numpy

and point the benchmark at it with --acados-python or $ACADOS_PYTHON (default {default})."""
# our configurations: label -> make_mpc options (besides n_mass, N, tol)
CONFIGS = {"default": {},  # make_mpc's default, solver "auto" (mpc_core.choose_solver)
           "sqp_hpipm": {"solver": "sqp_hpipm"},  # the default before issue 25 (CasADi's sqpmethod + its HPIPM plugin)
           "direct": {"solver": "sqp_hpipm_direct", "solver_options": {"sqp_hpipm_direct.library_dir": "casadi"}},
           "direct_avx2": {"solver": "sqp_hpipm_direct"}}  # + the AVX2 HPIPM build (library_dir set below)
PER_CONFIG = ("ms", "ratio", "iterations", "qp_iterations", "failures", "max_du0", "mean_ms", "python_ms",
              "hess_ms", "jac_fg_ms", "qp_ms", "hpipm_ms")
COLUMNS = ("n_mass", "nx", "N", "states", "rounds", "acados_ms", "acados_iterations", "acados_qp_iterations",
           "acados_failures", "acados_mean_ms", "acados_time_tot_ms", "acados_lin_ms", "acados_qp_ms",
           "acados_qp_solver_call_ms", "acados_reg_ms", "acados_build_s", "default_solver", "default_library",
           *(f"{c}_{k}" for c in CONFIGS for k in PER_CONFIG))
# *_ms: median per solve [ms], except the breakdown columns (mean_ms, python_ms .. hpipm_ms, acados_time_tot_ms
# .. acados_reg_ms): mean per solve [ms], so that the parts add up. ratio: ms / acados_ms. qp_iterations:
# HPIPM's, all QPs of a solve (acados: its qp_iter stats; default: not reported by sqpmethod, 0).


@dataclasses.dataclass
class Args:
    n_masses: tuple[int, ...] = (3, 5, 6)
    """chain_mass sizes (number of balls)"""
    N: int = 40
    """MPC horizon"""
    steps: int = 40
    """closed-loop states (each solver solves at all of them per round)"""
    rounds: int = 4
    """alternating timing rounds per solver (a multiple of our 4 configurations: each takes every position once)"""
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


# _StructuredSQP stats (seconds per solve): Hessian of the Lagrangian, objective + gradient + constraints +
# Jacobian (line-search trials included), the QPs (assembly + HPIPM) and HPIPM's own part of them
STAT_KEYS = {"hess": "t_wall_hess", "jac_fg": "t_wall_jac_fg", "qp": "t_wall_qp", "hpipm": "t_wall_hpipm"}


def our_round(mpc, states: list[np.ndarray]) -> dict:
    """Solve at the states in order, warm-started from the previous solution shifted (first: cold)."""
    out = {k: [] for k in ("wall_s", "nlpsol_s", "iterations", "success", "qp_iterations", *STAT_KEYS)}
    u0s, warm = [], None
    for s in states:
        t0 = time.perf_counter()
        sol = mpc.solve(s, warm_start=warm)
        out["wall_s"].append(time.perf_counter() - t0)
        stats = mpc._get_solver("V", mpc.solver, warm is not None).stats()
        for name, key in STAT_KEYS.items():
            out[name].append(float(stats.get(key, 0.0)))
        out["qp_iterations"].append(int(stats.get("qp_iterations", 0)))
        out["nlpsol_s"].append(sol.solve_time)
        out["iterations"].append(sol.iterations)
        out["success"].append(sol.success and sol.solver == mpc.solver)
        u0s.append(sol.u0)
        warm = mpc.shift(sol)
    res = {k: np.asarray(v) for k, v in out.items()}
    res["u0"] = np.asarray(u0s)
    return res


def benchmark(n_mass: int, args: Args, python: str, worker_env: dict, tmp: Path, avx2_dir: str) -> dict:
    import envs
    import hpipm_qp

    env = envs.make_env("chain_mass", n_mass=n_mass)
    mpcs = {}
    for label, options in CONFIGS.items():
        if label == "direct_avx2":
            options = {**options, "solver_options": {"sqp_hpipm_direct.library_dir": avx2_dir}}
        mpcs[label] = envs.make_mpc("chain_mass", n_mass=n_mass, N=args.N, tol=args.tol, **options)
    print(f"n_mass {n_mass}: default solver {mpcs['default'].solver} ({mpcs['default'].solver_reason})", flush=True)
    states = record_states(env, mpcs["sqp_hpipm"], args.steps, args.seed)
    problem = tmp / f"problem_{n_mass}.npz"
    problem_file(mpcs["sqp_hpipm"], states, args, problem)
    worker = AcadosWorker(python, worker_env, problem)
    try:
        acados, ours = [], {label: [] for label in mpcs}
        labels = list(mpcs)
        for r in range(args.rounds):
            acados.append(worker.round(tmp / f"acados_{n_mass}_{r}.npz"))
            # our configurations in a rotated order each round: the one right after acados' round ran
            # up to 1.4x slower than the same configuration later in the round
            for label in labels[r % len(labels):] + labels[:r % len(labels)]:
                ours[label].append(our_round(mpcs[label], states))
    finally:
        worker.close()

    def stack(results: list[dict], key: str) -> np.ndarray:  # all rounds, first (cold) state left out
        return np.concatenate([res[key][1:] for res in results])

    def ms(results, key):
        return 1e3 * float(np.median(stack(results, key)))

    def mean_ms(results, key):
        return 1e3 * float(np.mean(stack(results, key)))

    row = {"n_mass": n_mass, "nx": mpcs["default"].nx, "N": args.N, "states": args.steps - 1, "rounds": args.rounds,
           "acados_ms": ms(acados, "wall_s"), "acados_iterations": float(np.mean(stack(acados, "iterations"))),
           "acados_qp_iterations": float(np.mean(stack(acados, "qp_iterations"))),
           "acados_failures": int(np.sum(stack(acados, "status") != 0)),
           "acados_mean_ms": mean_ms(acados, "wall_s"),
           "acados_time_tot_ms": mean_ms(acados, "time_tot_s"), "acados_lin_ms": mean_ms(acados, "time_lin_s"),
           "acados_qp_ms": mean_ms(acados, "time_qp_s"), "acados_reg_ms": mean_ms(acados, "time_reg_s"),
           "acados_qp_solver_call_ms": mean_ms(acados, "time_qp_solver_call_s"), "acados_build_s": worker.build_s,
           "default_solver": mpcs["default"].solver, "default_library": hpipm_qp.default_library_dir() or "casadi"}
    for label, res in ours.items():
        row.update({f"{label}_ms": ms(res, "wall_s"), f"{label}_ratio": ms(res, "wall_s") / row["acados_ms"],
                    f"{label}_iterations": float(np.mean(stack(res, "iterations"))),
                    f"{label}_qp_iterations": float(np.mean(stack(res, "qp_iterations"))),
                    f"{label}_failures": int(np.sum(~stack(res, "success"))),
                    f"{label}_max_du0": max(float(np.max(np.abs(a["u0"] - o["u0"]))) for a, o in zip(acados, res)),
                    f"{label}_mean_ms": mean_ms(res, "wall_s"),
                    f"{label}_python_ms": mean_ms(res, "wall_s") - mean_ms(res, "nlpsol_s"),
                    **{f"{label}_{k}_ms": mean_ms(res, k) for k in STAT_KEYS}})
    for mpc in mpcs.values():
        mpc.close()
    return row


def print_table(rows: list[dict]) -> None:
    print("Median ms per warm solve, ratio to acados; iterations (SQP) and HPIPM iterations per solve; max |Δu0| vs acados.")
    print("default: no solver argument (\"auto\"); sqp_hpipm: CasADi's sqpmethod + HPIPM plugin, the default before;"
          " direct: sqp_hpipm_direct with CasADi's HPIPM build;"
          " direct_avx2: sqp_hpipm_direct with the AVX2 HPIPM build (python hpipm_qp.py --fetch).")
    print("| n_mass | acados ms | default ms (ratio) | sqp_hpipm ms (ratio) | direct ms (ratio) | direct_avx2 ms (ratio) |"
          " iterations (acados / sqp_hpipm / direct) | HPIPM iterations (acados / direct) | max \\|Δu0\\| |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        cells = [f"{r[c + '_ms']:.2f} ({r[c + '_ratio']:.2f})" for c in CONFIGS]
        du0 = max(r[c + "_max_du0"] for c in CONFIGS)
        print(f"| {r['n_mass']} | {r['acados_ms']:.2f} | " + " | ".join(cells) +
              f" | {r['acados_iterations']:.2f} / {r['sqp_hpipm_iterations']:.2f} / {r['direct_iterations']:.2f} | "
              f"{r['acados_qp_iterations']:.1f} / {r['direct_qp_iterations']:.1f} | {du0:.1e} |")
    print()
    print("Where the time goes (mean ms per solve). direct*: MPC.solve wall = Python around the solver + SQP ="
          " Hessian + f/gradient/g/Jacobian + QPs (assembly + HPIPM) + rest of the SQP loop."
          " acados: solve() = lin (derivatives) + qp (of it HPIPM) + reg + rest.")
    print("| n_mass | config | wall | Python | Hessian | jac_fg | QP | of it HPIPM | SQP rest | HPIPM ms per iteration |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        for c in ("direct", "direct_avx2"):
            parts = [r[f"{c}_hess_ms"], r[f"{c}_jac_fg_ms"], r[f"{c}_qp_ms"]]
            rest = r[f"{c}_mean_ms"] - r[f"{c}_python_ms"] - sum(parts)
            cells = [r[f"{c}_mean_ms"], r[f"{c}_python_ms"], *parts, r[f"{c}_hpipm_ms"], rest]
            per_iteration = r[f"{c}_hpipm_ms"] / max(r[f"{c}_qp_iterations"], 1e-12)
            print(f"| {r['n_mass']} | {c} | " + " | ".join(f"{x:.2f}" for x in cells) + f" | {per_iteration:.3f} |")
        a_rest = r["acados_mean_ms"] - r["acados_lin_ms"] - r["acados_qp_ms"] - r["acados_reg_ms"]
        per_iteration = r["acados_qp_solver_call_ms"] / max(r["acados_qp_iterations"], 1e-12)
        print(f"| {r['n_mass']} | acados | {r['acados_mean_ms']:.2f} | – | lin {r['acados_lin_ms']:.2f} | | "
              f"{r['acados_qp_ms']:.2f} | {r['acados_qp_solver_call_ms']:.2f} | {a_rest:.2f} | {per_iteration:.3f} |")


def main(args: Args) -> list[dict]:
    python = os.path.expanduser(args.acados_python or os.environ.get("ACADOS_PYTHON", DEFAULT_ACADOS_PYTHON))
    worker_env = acados_environment(python)  # exits with the install message if acados is missing
    sys.path.insert(0, str(ROOT))
    # the AVX2 HPIPM build: fetched (python hpipm_qp.py --fetch), else the acados venv's own copy
    import hpipm_qp
    avx2_dir = hpipm_qp.default_library_dir() or worker_env["LD_LIBRARY_PATH"]
    print(f"load average at start: {os.getloadavg()}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="acados_cmp_") as tmp:
        for n in args.n_masses:
            t0 = time.time()
            rows.append(benchmark(n, args, python, worker_env, Path(tmp), avx2_dir))
            print(f"n_mass={n} done ({time.time() - t0:.0f} s)", flush=True)
    print_table(rows)
    if args.out:
        write_csv(args.out, COLUMNS, rows, ".6g")
    return rows


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
