"""hvac: the untrained economic MPC against the thermostat baseline, full episodes.

For each seed, one episode (N_DAYS days of 15-minute steps) with the thermostat
(`envs.hvac.thermostat_action`) and one with the untrained MPC (`envs.hvac.make_mpc()`,
warm-started by `mpc.shift`), same weather, prices and forecasts. Prints and writes
(CSV) the episode return [€], the energy cost [€], the comfort violation [K·h] and the MPC's
solve failures and wall time.

    python benchmarks/hvac_baselines.py --seeds 1 2 3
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
from benchmarks import write_csv  # noqa: E402
import envs  # noqa: E402
from envs import hvac  # noqa: E402

COLUMNS = ("seed", "policy", "return_eur", "energy_eur", "violation_kh", "failures", "wall_s")


@dataclasses.dataclass
class Args:
    seeds: tuple[int, ...] = (1, 2, 3)
    """env seeds (one episode each)"""
    n_days: int = hvac.N_DAYS
    """episode length [days]"""
    out: str = "benchmarks/results/hvac_baselines.csv"
    """CSV output ("" for none)"""


def episode(policy, seed: int, n_days: int, mpc=None) -> dict:
    """One episode with `policy(obs) -> action` (thermostat) or the MPC (warm-started)."""
    env = envs.make_env("hvac", n_days=n_days)
    obs, _ = env.reset(seed=seed)
    row = {"return_eur": 0.0, "energy_eur": 0.0, "violation_kh": 0.0, "failures": 0}
    previous, done, t0 = None, False, time.perf_counter()
    while not done:
        if mpc is None:
            action = policy(obs)
        else:
            x, stages = hvac.mpc_inputs(obs, mpc.N)
            sol = mpc.solve(x, p_stage=stages, warm_start=None if previous is None else mpc.shift(previous))
            row["failures"] += int(not sol.success)
            action, previous = sol.u0, sol
        obs, reward, terminated, truncated, info = env.step(action)
        row["return_eur"] += reward
        row["energy_eur"] += info["energy_cost"]
        row["violation_kh"] += info["constraint_violation"] * hvac.DT_H
        done = terminated or truncated
    row["wall_s"] = time.perf_counter() - t0
    return row


def main(args: Args) -> list[dict]:
    mpc = hvac.make_mpc()
    rows = []
    for seed in args.seeds:
        rows.append({"seed": seed, "policy": "thermostat", **episode(hvac.thermostat_action, seed, args.n_days)})
        rows.append({"seed": seed, "policy": "untrained_mpc", **episode(None, seed, args.n_days, mpc)})
    print("| seed | policy | return [€] | energy [€] | violation [K·h] | failures | wall [s] |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seed']} | {r['policy']} | {r['return_eur']:.2f} | {r['energy_eur']:.2f} | "
              f"{r['violation_kh']:.3f} | {r['failures']} | {r['wall_s']:.1f} |")
    for policy in ("thermostat", "untrained_mpc"):
        returns = [r["return_eur"] for r in rows if r["policy"] == policy]
        print(f"{policy}: mean return {np.mean(returns):.2f} ± {np.std(returns):.2f} € over {len(returns)} seeds")
    if args.out:
        print(f"wrote {write_csv(args.out, COLUMNS, rows)}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args))
