"""benchmarks/critic_refit_check.py: its critic refit learns the action gradient of a known Q."""

import types

import gymnasium
import numpy as np
import pytest
import torch

from benchmarks import critic_refit_check


@pytest.mark.parametrize("start_from_checkpoint", [False, True])
def test_refit_critic_learns_the_action_gradient_of_a_bandit(start_from_checkpoint):
    """One-step episodes (done = 1) with reward −(a − s)²: Q(s, a) = −(a − s)², so ∂Q/∂a at a = 0 is
    2s. The refitted critic's action gradient must have that sign and size (to 30 %) at states it saw."""
    env = types.SimpleNamespace(observation_space=gymnasium.spaces.Box(-1, 1, (1,)),
                                action_space=gymnasium.spaces.Box(-1, 1, (1,)))
    run_args = types.SimpleNamespace(learning_rate=1e-3, target_policy_noise=0.2, noise_clip=0.5, gamma=0.9,
                                     policy_frequency=2, tau=0.005)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (2000, 1))
    actions = np.clip(rng.normal(0, 0.5, (2000, 1)), -1, 1)
    data = {"obs": obs, "actions": actions, "rewards": -((actions - obs) ** 2).ravel(), "next_obs": obs,
            "dones": np.ones(2000), "next_actions": np.zeros((2000, 1))}
    start = None
    if start_from_checkpoint:  # a critic trained on other data (rewards of the opposite sign) first
        other, _ = critic_refit_check.refit_critic(env, run_args, {**data, "rewards": -data["rewards"]}, rng, steps=300, batch=64)
        start = {name: other.state_dict() for name in ("qf1", "qf2", "qf1_target", "qf2_target")}
    qf, loss = critic_refit_check.refit_critic(env, run_args, data, rng, start=start, steps=800, batch=64)
    s = torch.tensor([[-0.6], [-0.3], [0.3], [0.6]])
    a = torch.zeros(4, 1, requires_grad=True)
    grad = torch.autograd.grad(qf(s, a).sum(), a)[0].numpy().ravel()
    np.testing.assert_allclose(grad, 2 * s.numpy().ravel(), rtol=0.3)
    assert loss < 0.01
