"""cartpole: the untrained swing-up MPC on the true cart-pole, full episodes.

For each seed, one episode (N_STEPS steps of DT_S) with `envs.cartpole.make_mpc(solver=...)`
at tolerance 1e-6, warm-started by `mpc.shift`: prints the return, the steps with the pole
within 0.2 rad of upright, the first such step, solve failures and the wall time.

    python benchmarks/cartpole_untrained.py --seeds 1 2 3 4 5
    python benchmarks/cartpole_untrained.py --horizon 20      # the horizon of mpc_td3.py
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402
from envs import cartpole  # noqa: E402

UPRIGHT_RAD = 0.2  # |θ| below this counts as upright


@dataclasses.dataclass
class Args:
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    """env seeds (one episode each)"""
    solver: str = "ipopt"
    """MPC solver (mpc_core.SOLVERS)"""
    horizon: int = 40
    """MPC horizon N (make_mpc's default; mpc_td3.py uses RL_DEFAULTS.horizon = 20)"""


def main(args: Args) -> list[dict]:
    mpc = cartpole.make_mpc(N=args.horizon, solver=args.solver, tol=1e-6)
    rows = []
    print("| seed | return | upright steps | first upright step | failures | wall [s] |")
    print("|---|---|---|---|---|---|")
    for seed in args.seeds:
        env = envs.make_env("cartpole")
        obs, _ = env.reset(seed=seed)
        total, upright, first, failures, previous, t0 = 0.0, 0, None, 0, None, time.perf_counter()
        for k in range(cartpole.N_STEPS):
            sol = mpc.solve(obs, warm_start=None if previous is None else mpc.shift(previous))
            failures += int(not sol.success)
            obs, reward, _, _, _ = env.step(sol.u0)
            total, previous = total + reward, sol
            if abs(obs[1]) < UPRIGHT_RAD:
                upright += 1
                first = k + 1 if first is None else first
        row = {"seed": seed, "return": total, "upright": upright, "first": first, "failures": failures,
               "wall_s": time.perf_counter() - t0}
        rows.append(row)
        print(f"| {seed} | {total:.2f} | {upright} | {first} | {failures} | {row['wall_s']:.1f} |")
    returns = [r["return"] for r in rows]
    print(f"mean return {np.mean(returns):.2f} ± {np.std(returns):.2f} over {len(rows)} seeds ({args.solver}, N = {args.horizon}); wall time per episode {np.mean([r['wall_s'] for r in rows]):.2f} s")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
