"""--theta-optimizer: rl_common.SharedScaleAdam against a reference written here (numpy) and against
torch's Adam, its task default, its checks, and what a model saved before the option resumes with."""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import pytest
import torch

import envs
import mpc_ddpg
import mpc_td3
import rl_common
from test_td3_ddpg import TINY

BETAS, EPS = (0.9, 0.999), 1e-8


def reference_steps(theta0: np.ndarray, gradients: list[np.ndarray], lr: float) -> np.ndarray:
    """Adam with one second moment per tensor, the mean of g² over its entries (numpy, float64)."""
    theta, m, v = theta0.copy(), np.zeros_like(theta0), 0.0
    for t, g in enumerate(gradients, start=1):
        m = BETAS[0] * m + (1 - BETAS[0]) * g
        v = BETAS[1] * v + (1 - BETAS[1]) * np.mean(g**2)
        theta = theta - lr * (m / (1 - BETAS[0] ** t)) / (np.sqrt(v / (1 - BETAS[1] ** t)) + EPS)
    return theta


def run(optimizer_class, theta0, gradients, lr, **group):
    theta = torch.nn.Parameter(torch.tensor(theta0))
    optimizer = optimizer_class([{"params": [theta], **group}], lr=lr)
    for g in gradients:
        theta.grad = torch.tensor(g)
        optimizer.step()
    return theta.detach().numpy(), optimizer


def test_shared_scale_adam_against_a_reference_and_per_entry_adam():
    rng = np.random.default_rng(0)
    # entries of gradients 1e-3 ... 1e2 apart in size, as θ's are (linear_system: norm 300-700)
    scales = np.array([1e-3, 1e-1, 1.0, 10.0, 100.0])
    theta0, gradients = rng.normal(size=5), [scales * rng.normal(size=5) for _ in range(6)]
    got, optimizer = run(rl_common.SharedScaleAdam, theta0, gradients, 1e-2)
    np.testing.assert_allclose(got, reference_steps(theta0, gradients, 1e-2), rtol=1e-12, atol=1e-15)
    assert optimizer.state_dict()["state"][0]["exp_avg_sq"].shape == ()  # one scale for the tensor
    # a group with shared_scale=False is torch's Adam
    per_entry, _ = run(rl_common.SharedScaleAdam, theta0, gradients, 1e-2, shared_scale=False)
    adam, _ = run(torch.optim.Adam, theta0, gradients, 1e-2)
    np.testing.assert_allclose(per_entry, adam, rtol=1e-12, atol=1e-15)
    assert not np.allclose(got, adam, rtol=1e-3)


def test_the_first_step_is_along_the_gradient_with_rms_length_lr():
    """Adam's first step is lr·sign(g): its cosine with g is ‖g‖₁/(√n‖g‖₂) (0.49 here);
    SharedScaleAdam's is −lr·g/RMS(g), cosine 1."""
    g = np.array([1e-2, 0.5, -3.0, 40.0])
    theta0 = np.zeros(4)
    step = run(rl_common.SharedScaleAdam, theta0, [g], 1e-3)[0] - theta0
    np.testing.assert_allclose(step, -1e-3 * g / np.sqrt(np.mean(g**2)), rtol=1e-6)
    adam_step = run(torch.optim.Adam, theta0, [g], 1e-3)[0] - theta0
    cosine = lambda a, b: a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    assert cosine(-step, g) == pytest.approx(1.0, abs=1e-12) and cosine(-adam_step, g) < 0.6


def test_bad_settings_are_errors_naming_them():
    with pytest.raises(ValueError, match="SharedScaleAdam needs lr > 0"):
        rl_common.SharedScaleAdam([torch.nn.Parameter(torch.zeros(2))], lr=-1.0)
    with pytest.raises(SystemExit, match="--theta-optimizer must be one of adam, shared-scale-adam, got 'sgd'"):
        rl_common.validate_args(rl_common.with_task_defaults(mpc_td3.Args(env="linear_system", theta_optimizer="sgd")))


def test_theta_optimizer_is_a_task_default_and_what_old_models_resume_with():
    assert envs.rl_defaults("linear_system").theta_optimizer == "shared-scale-adam"
    for script in (mpc_td3, mpc_ddpg):
        assert script.with_task_defaults(script.Args(env="linear_system")).theta_optimizer == "shared-scale-adam"
        assert script.with_task_defaults(script.Args(env="chain_mass")).theta_optimizer == "adam"
        assert script.with_task_defaults(script.Args(env="linear_system", theta_optimizer="adam")).theta_optimizer == "adam"
    # a model saved before the option existed trained with Adam: its saved arguments say so
    saved = {"args": {"env": "linear_system", "theta_lr": 1e-4}}
    assert rl_common.saved_args(saved, mpc_td3.Args).theta_optimizer == "adam"
    saved["args"]["theta_optimizer"] = "shared-scale-adam"
    assert rl_common.saved_args(saved, mpc_td3.Args).theta_optimizer == "shared-scale-adam"


@pytest.mark.parametrize("script", [mpc_td3, mpc_ddpg], ids=["td3", "ddpg"])
def test_a_run_steps_theta_with_the_chosen_optimizer(script, tmp_path, monkeypatch):
    """The checkpoint's θ optimizer state: one second moment for θ (shared-scale-adam, linear_system's
    default) or one per entry (--theta-optimizer adam); the runs' θ differ."""
    monkeypatch.chdir(tmp_path)
    results = {name: script.main(script.Args(env="linear_system", seed=2, theta_optimizer=name, **TINY))
               for name in rl_common.THETA_OPTIMIZERS}
    for name, result in results.items():
        saved = torch.load(result.outputs["checkpoint (θ, networks)"], weights_only=True)
        state = saved["resume"]["optimizers"]["actor_optimizer"]["state"][0]
        n_theta = len(result.theta_initial)
        assert state["exp_avg"].numel() >= n_theta > 1
        assert state["exp_avg_sq"].numel() == (1 if name == "shared-scale-adam" else state["exp_avg"].numel())
        assert saved["args"]["theta_optimizer"] == name
    assert results["adam"].theta != results["shared-scale-adam"].theta
