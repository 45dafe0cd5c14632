"""mpc_sac.py: the tanh-squashed Gaussian's log-density (against histograms of its samples, in the
action box's units), the mpc-param actor's gradient through the MPC (against central differences
at a fixed noise sample), its θ box, short real runs of the three actors (TensorBoard keys, θ
moves, --eval-model gives the run's return), --resume equals the uninterrupted run, bad
arguments and safe loading."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import glob
import math
import pickle
import re
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import tyro
from gymnasium.spaces import Box
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import envs
import mpc_sac
import mpc_td3
import rl_common
from benchmarks import learning_curves
from mpc_core import MPCLayer

TINY = dict(total_timesteps=160, learning_starts=50, actor_starts=100, batch_size=4, horizon=5, eval_episodes=1,
            eval_frequency=80, policy_frequency=2, validation_episodes=0)
MPC_KEYS = ("mpc/solve_time", "mpc/iterations", "mpc/failures", "mpc/degenerate_gradients", "mpc/sensitivity_time")
SAC_KEYS = ("charts/episodic_return", "charts/SPS", "losses/qf1_loss", "losses/qf2_loss", "losses/qf_loss",
            "losses/actor_loss", "losses/alpha", "losses/alpha_loss", "eval/episodic_return")


def scalars(run_name: str) -> set[str]:
    (event_file,) = glob.glob(f"runs/{run_name}/events.out.tfevents.*")
    acc = EventAccumulator(event_file)
    acc.Reload()
    return set(acc.Tags()["scalars"])


def stub_env(low, high, n_obs=2):
    """What the actors read of an env: the two spaces."""
    return SimpleNamespace(observation_space=Box(-np.inf, np.inf, (n_obs,), dtype=np.float64),
                           action_space=Box(np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)))


def linear_system_layer(**options):
    args = mpc_sac.with_task_defaults(mpc_sac.Args(env="linear_system", horizon=5, **options))
    return args, MPCLayer(mpc_sac.make_mpc(args))


# --- the squashed Gaussian -------------------------------------------------------------------------

def density_at(get_action, a, scale, bias, mean, std):
    """exp(log π) at the actions a (n, 1) through the actor's own get_action: the noise that maps to a."""
    noise = ((torch.atanh((a - bias) / scale) - mean) / std).float()
    actions, log_prob = get_action(noise)
    torch.testing.assert_close(actions, a.float(), rtol=1e-4, atol=1e-4)  # (the inverse map is right)
    return log_prob.double().exp()


def assert_histogram_matches(samples, density, low, high, bins=40):
    """The samples' histogram per bin against ∫ density da over the bin (trapezoid on 200 points
    spaced evenly in z = atanh(y), dense where the density piles up at the box's ends): within 4
    binomial standard deviations plus 0.2 % of the bin's mass; the density integrates to 1."""
    edges = np.linspace(low, high, bins + 1)
    counts, _ = np.histogram(samples, edges)
    n = samples.size
    scale, bias = (high - low) / 2, (high + low) / 2
    z_edges = np.arctanh(np.clip((edges - bias) / scale, -1 + 1e-6, 1 - 1e-6))  # (float32 actors: not closer)
    mass = []
    for z_lo, z_hi in zip(z_edges[:-1], z_edges[1:]):
        grid = bias + scale * np.tanh(np.linspace(z_lo, z_hi, 200))
        mass.append(np.trapezoid(density(grid), grid))
    mass = np.array(mass)
    assert mass.sum() == pytest.approx(1.0, abs=2e-3)
    frequency = counts / n
    tolerance = 4 * np.sqrt(mass * (1 - mass) / n) + 2e-3 * mass + 1e-5
    assert np.all(np.abs(frequency - mass) <= tolerance), np.max(np.abs(frequency - mass) / tolerance)


@pytest.mark.parametrize("mean,log_std", [(0.4, -0.3), (-1.5, 0.4), (0.0, -2.0)])
def test_mlp_actor_log_prob_is_the_density_of_its_actions(mean, log_std):
    """CleanRL's MLP actor on the action box [−2, 4]: log π(a|s) (with the log(1 − tanh²) correction
    and the box's scale 3) is the density of the sampled actions."""
    torch.manual_seed(0)
    actor = mpc_sac.Actor(stub_env([-2.0], [4.0]))
    with torch.no_grad():  # a chosen mean and log σ for every observation
        actor.fc_mean.weight.zero_()
        actor.fc_mean.bias.fill_(mean)
        actor.fc_logstd.weight.zero_()
        actor.fc_logstd.bias.fill_(math.atanh((log_std - mpc_sac.LOG_STD_MIN) / 3.5 - 1))
    n = 400_000
    obs = torch.zeros(n, 2)
    with torch.no_grad():
        _, got_log_std = actor.distribution(obs[:1])
        assert got_log_std.item() == pytest.approx(log_std, abs=1e-5)
        samples, _ = actor.get_action(obs)
        std = math.exp(log_std)

        def density(a):
            a = torch.as_tensor(a, dtype=torch.float64)[:, None]
            return density_at(lambda noise: actor.get_action(obs[: a.shape[0]], noise=noise), a, 3.0, 1.0, mean,
                              std).numpy()

        assert_histogram_matches(samples.numpy().ravel(), density, -2.0, 4.0)


def test_mpc_actor_samples_around_the_mpc_action_with_its_density():
    """--actor mpc on the action box [−2, 4] (the MPC's own bounds are inside it): the samples'
    median is the MPC's u0 (the mean of z maps to u0), their histogram is exp(log π) with
    --entropy squashed (the log-density of the squashed action)."""
    torch.manual_seed(0)
    args, layer = linear_system_layer()
    actor = mpc_sac.MPCActor(layer, args.env, "exp", (), stub_env([-2.0], [4.0]), "squashed")
    with torch.no_grad():
        actor.log_std_raw.fill_(math.atanh((-0.7 - mpc_sac.LOG_STD_MIN) / 3.5 - 1))  # log σ = −0.7
        obs = torch.tensor([[0.5, 0.3]])
        u0 = actor(obs)
        n = 300_000
        samples, log_prob = actor.get_action(obs.expand(n, -1), u0=u0.expand(n, -1))
        assert np.median(samples.numpy()) == pytest.approx(u0.item(), abs=0.01)
        a, lp = actor.get_action(obs, noise=torch.zeros(1, 1))  # the noise-free sample is u0
        torch.testing.assert_close(a, u0)
        mean = math.atanh((u0.item() - 1.0) / 3.0)

        def density(points):
            points = torch.as_tensor(points, dtype=torch.float64)[:, None]
            return density_at(lambda noise: actor.get_action(obs, noise=noise, u0=u0.expand(points.shape[0], -1)),
                              points, 3.0, 1.0, mean, math.exp(-0.7)).numpy()

        assert_histogram_matches(samples.numpy().ravel(), density, -2.0, 4.0)


def test_squashed_gaussian_is_finite_far_out():
    """log(1 − tanh²z) in its exact form: finite where tanh z rounds to ±1."""
    y, log_prob = mpc_sac.squashed_gaussian(torch.tensor([[30.0, -30.0]]), torch.zeros(1, 2), torch.zeros(1, 2))
    assert torch.all(y.abs() == 1) and torch.isfinite(log_prob).all()
    # against the textbook form where it is accurate
    mean, log_std, noise = torch.tensor([[0.3]], dtype=torch.float64), torch.tensor([[-0.2]], dtype=torch.float64), \
        torch.tensor([[0.7]], dtype=torch.float64)
    z = mean + log_std.exp() * noise
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(z) - torch.log(1 - torch.tanh(z) ** 2)
    torch.testing.assert_close(mpc_sac.squashed_gaussian(mean, log_std, noise)[1], expected.sum(-1))
    # in a box bias + scale·y the density is p(y) / scale (a's units); the noise's density has no box in it
    scale, bias = torch.tensor([3.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)
    a, log_prob = mpc_sac.squashed_gaussian(mean, log_std, noise, scale=scale, bias=bias)
    torch.testing.assert_close(a, 1.0 + 3.0 * torch.tanh(z))
    torch.testing.assert_close(log_prob, expected.sum(-1) - math.log(3.0))
    _, log_prob_noise = mpc_sac.squashed_gaussian(mean, log_std, noise, "noise", scale=scale, bias=bias)
    torch.testing.assert_close(log_prob_noise, torch.distributions.Normal(0.0, log_std.exp()).log_prob(
        log_std.exp() * noise).sum(-1))



@pytest.mark.parametrize("x0,where", [(-0.03, "near the bound"), (0.5, "inside")])
def test_mpc_actor_entropy_of_the_noise_and_of_the_action(x0, where):
    """--actor mpc on linear_system (action box [−1, 1]) at a state whose u0 is 0.96 (near the
    bound) or inside, one fixed noise: the sampled action and its θ gradient are the same for both
    --entropy choices. "noise": log π is the Gaussian's log N(ε) − log σ, with no θ gradient.
    "squashed": log π of the squashed action, whose θ gradient matches central differences (u0
    re-solved) and, near the bound, is many times the action's own θ gradient."""
    args, layer = linear_system_layer()
    env = mpc_sac.make_env(args)
    actors = {entropy: mpc_sac.MPCActor(layer, args.env, "exp", (), env, entropy).double()  # (float64: the FD below)
              for entropy in ("noise", "squashed")}
    obs, noise = torch.tensor([[x0, 0.0]]), torch.tensor([[0.3]], dtype=torch.float64)
    got = {}
    for entropy, actor in actors.items():
        a, log_pi = actor.get_action(obs, noise=noise)
        got[entropy] = (a.detach(), log_pi.detach(), *torch.autograd.grad(a.sum(), actor.theta_raw, retain_graph=True),
                        *torch.autograd.grad(log_pi.sum(), [actor.theta_raw, actor.log_std_raw], allow_unused=True,
                                             materialize_grads=True))
    u0 = actors["squashed"](obs).item()
    assert (0.9 < abs(u0) < 0.99) == (where == "near the bound")
    (a_n, lp_n, da_n, dlp_n, dsigma_n), (a_a, lp_a, da_a, dlp_a, _) = got["noise"], got["squashed"]
    torch.testing.assert_close(a_n, a_a, rtol=0, atol=0)
    torch.testing.assert_close(da_n, da_a, rtol=0, atol=0)  # the critic's path to θ
    log_std = mpc_sac.log_std_of(actors["noise"].log_std_raw.detach())
    torch.testing.assert_close(lp_n, (-0.5 * noise**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1))
    assert torch.all(dlp_n == 0) and torch.all(dsigma_n != 0)
    actor, h = actors["squashed"], 1e-5
    fd = torch.zeros_like(actor.theta_raw)
    with torch.no_grad():
        for i in range(fd.numel()):
            values = []
            for sign in (1, -1):
                actor.theta_raw[i] += sign * h
                values.append(actor.get_action(obs, noise=noise)[1].item())
                actor.theta_raw[i] -= sign * h
            fd[i] = (values[0] - values[1]) / (2 * h)
    assert torch.count_nonzero(fd) > 0
    torch.testing.assert_close(dlp_a, fd, rtol=2e-3, atol=2e-3 * fd.abs().max().item())
    if where == "near the bound":  # the entropy's pull, through d atanh(y)/dy = 1/(1 − y²) ≈ 13 at y = 0.96,
        assert dlp_a.abs().max() > 10 * da_a.abs().max()  # outweighs the action's own θ gradient

# --- mpc-param -------------------------------------------------------------------------------------

def param_actor(hidden=(8,), bounds=(), scale=2.0, task="linear_system", entropy="noise", **options):
    args = mpc_sac.with_task_defaults(mpc_sac.Args(env=task, horizon=5, **options))
    env = mpc_sac.make_env(args)
    layer = MPCLayer(mpc_sac.make_mpc(args))
    reference_obs, _ = env.reset(seed=0)
    return mpc_sac.ParamActor(layer, task, hidden, bounds, scale, env, reference_obs, entropy)


def test_theta_box_and_the_initial_mean():
    actor = param_actor()
    theta0 = np.asarray(actor.layer.mpc.theta)
    half = 0.5 * np.maximum(np.abs(theta0), 1.0)  # linear_system: signed θ, scale 2
    np.testing.assert_allclose(actor.theta_lo.numpy(), theta0 - half)
    np.testing.assert_allclose(actor.theta_hi.numpy(), theta0 + half)
    assert list(actor.theta_by_name().values()) == pytest.approx(theta0.tolist(), abs=1e-6)  # μ(s) starts at θ0
    with torch.no_grad():
        actor.fc_mean.weight.normal_()
        actor.fc_mean.bias.mul_(40.0)  # far out: θ stays in its box
        y, _ = mpc_sac.squashed_gaussian(actor.mean(torch.randn(64, 2)), torch.zeros(64, 12))
        theta = actor.to_theta(y)
    assert torch.all(theta >= actor.theta_lo) and torch.all(theta <= actor.theta_hi)
    # positive groups scale θ0; --theta-bounds win where given; a global mean has no network
    chain = param_actor(hidden=(), task="chain_mass", bounds=("k_0_0=0.5,3",), scale=4.0, learn=("k",))
    theta0 = np.asarray(chain.layer.mpc.theta)
    names = chain.names
    lo, hi = chain.theta_lo.numpy(), chain.theta_hi.numpy()
    for i, name in enumerate(names):
        expected = (0.5, 3.0) if name == "k_0_0" else (theta0[i] / 4, theta0[i] * 4)
        assert (lo[i], hi[i]) == pytest.approx(expected), name
    assert chain.fc_mean is None and "global_mean" in dict(chain.named_parameters())
    assert list(chain.theta_by_name().values()) == pytest.approx(theta0.tolist(), rel=1e-5)
    with pytest.raises(ValueError, match="no θ entry or group"):
        param_actor(bounds=("nonsense=0,1",))


@pytest.mark.parametrize("alpha,entropy", [(0.0, "noise"), (0.3, "noise"), (0.3, "squashed")])
def test_param_actor_loss_gradient_reaches_the_network_through_the_mpc(alpha, entropy):
    """The actor loss α log π(θ|s) − Q(s, u0*(s; θ)), θ = squash(μ_W(s) + σ ε) at a fixed ε: the
    gradient in a weight of the first layer and in one of the last equals the central difference
    of the loss (α = 0, or --entropy noise, whose log π has no μ: the gradient is only through the
    MPC's ∂π/∂θ; with "squashed" also through log(1 − tanh²z))."""
    torch.manual_seed(1)
    actor = param_actor(mpc_tol=1e-12, entropy=entropy).double()
    with torch.no_grad():
        for p in actor.parameters():
            if p is not actor.layer.theta:
                p.add_(0.3 * torch.randn_like(p))
    obs = torch.tensor([[0.5, 0.3], [-0.4, 0.6], [0.9, -0.2]], dtype=torch.float64)
    noise = torch.randn(3, actor.layer.mpc.n_theta, dtype=torch.float64)
    target = torch.tensor([[0.3], [-0.2], [0.1]], dtype=torch.float64)

    def loss():
        actions, log_prob = actor.get_action(obs, noise=noise)
        assert actor.last_success.all()
        q = -((actions - target) ** 2).sum(1) * torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
        return (alpha * log_prob - q).mean()

    actor.zero_grad()
    loss().backward()
    checked = []  # in the first layer and the last: the weight of the largest gradient and one other
    for weight in (actor.hidden[0].weight, actor.fc_mean.weight):
        largest = np.unravel_index(weight.grad.abs().argmax().item(), weight.shape)
        checked += [(weight, tuple(int(i) for i in largest)), (weight, (weight.shape[0] - 2, 1))]
    for weight, index in checked:
        grad = weight.grad[index].item()
        eps = 1e-5
        with torch.no_grad():
            weight[index] += eps
            up = loss().item()
            weight[index] -= 2 * eps
            down = loss().item()
            weight[index] += eps
        assert grad == pytest.approx((up - down) / (2 * eps), rel=1e-4, abs=1e-9)
    assert all(abs(w.grad[i].item()) > 1e-4 for w, i in checked[::2])  # (weights that matter)
    _, log_prob = actor.get_action(obs, noise=noise)
    if entropy == "noise":  # the Gaussian's density of z: no weight of μ in it
        torch.testing.assert_close(log_prob, mpc_sac.noise_log_prob(noise, mpc_sac.log_std_of(actor.log_std_raw)))
        assert not log_prob.requires_grad or all(g is None for g in torch.autograd.grad(
            log_prob.sum(), [actor.hidden[0].weight, actor.fc_mean.weight], allow_unused=True))



# --- real runs -------------------------------------------------------------------------------------

@pytest.mark.parametrize("actor", ["mpc", "mpc-param", "mlp"])
def test_sac_trains_logs_and_evaluates_its_saved_model(actor, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    result = mpc_sac.main(mpc_sac.Args(env="linear_system", seed=3, actor=actor, save_model=True, **TINY))
    printed = capsys.readouterr().out
    for path in result.outputs.values():
        assert os.path.exists(path) and f"  {path}  (" in printed.split("wrote:")[-1], (path, printed)
    tags = scalars(result.run_name)
    assert set(SAC_KEYS) <= tags
    if actor == "mlp":
        assert not any(tag.startswith(("mpc/", "theta/")) for tag in tags) and result.solves == 0
    else:
        assert set(MPC_KEYS) <= tags and "losses/log_std_0" in tags
        assert {f"theta/{name}" for name in result.theta} <= tags
        theta, theta0 = np.array(list(result.theta.values())), np.array([result.theta_initial[n] for n in result.theta])
        assert np.all(np.isfinite(theta)) and np.max(np.abs(theta - theta0)) > 1e-5  # the actor updates moved θ
        # 30 steps 100 < step < 160 with step % 2 == 0: 2 actor updates each (CleanRL's compensation), 4 samples
        assert result.policy_gradients == 29 * 2 * 4
    assert [e[0] for e in result.evaluations] == [0, 80, 160] and np.isfinite(result.eval_return)
    # the learning-curve grid reads the same evaluations back from the run's TensorBoard events
    curve = learning_curves.tensorboard_curve(os.path.join("runs", result.run_name))
    assert [r["step"] for r in curve] == [0, 80, 160]
    assert [r["eval_return"] for r in curve] == pytest.approx([e[1] for e in result.evaluations], rel=1e-6)
    for path in (result.outputs["model"], result.outputs["checkpoint (θ, networks)"]):
        loaded = mpc_sac.main(mpc_sac.Args(eval_model=path, eval_episodes=1))
        assert loaded.eval_return == pytest.approx(result.eval_return, rel=1e-6)
        assert loaded.theta == pytest.approx(result.theta)
    (best_key,) = [key for key in result.outputs if key.startswith("best model")]
    best_step, best_return, _ = max(result.evaluations, key=lambda e: e[1])
    assert best_key == f"best model (step {best_step})"
    assert mpc_sac.main(mpc_sac.Args(eval_model=result.outputs[best_key], eval_episodes=1)).eval_return == \
        pytest.approx(best_return, rel=1e-6)


def test_param_actor_with_a_global_mean_and_its_target_entropy(tmp_path, monkeypatch):
    """--param-net-hidden without sizes: a global θ distribution; α tunes toward −n_θ."""
    monkeypatch.chdir(tmp_path)
    args = tyro.cli(mpc_sac.Args, args=["--env", "linear_system", "--actor", "mpc-param", "--param-net-hidden"])
    assert args.param_net_hidden == ()
    result = mpc_sac.main(mpc_sac.Args(**{**vars(args), **TINY, "total_timesteps": 130}))
    checkpoint = torch.load(result.outputs["checkpoint (θ, networks)"], weights_only=True)
    assert "global_mean" in checkpoint["actor"] and not any(k.startswith("hidden") for k in checkpoint["actor"])
    assert result.theta != result.theta_initial


def test_param_actor_validation_guard_puts_the_network_back(tmp_path, monkeypatch):
    """--actor mpc-param with a network step (--policy-lr 1e-2) that ruins the MPC on linear_system
    within 200 steps: without the guard the final model validates worse than θ0; with it, μ(s) is
    put back (its weights) and the final model validates at least as well as θ0 (J_val of the
    saved models recomputed by --eval-model on the validation seeds)."""
    monkeypatch.chdir(tmp_path)
    options = dict(env="linear_system", seed=1, actor="mpc-param", policy_lr=1e-2,
                   **{**TINY, "total_timesteps": 300, "eval_frequency": 100, "validation_episodes": 2})
    runs = {n: mpc_sac.main(mpc_sac.Args(**{**options, "validation_episodes": n})) for n in (2, 0)}

    def validation_return(result):
        return mpc_sac.main(mpc_sac.Args(eval_model=result.outputs["checkpoint (θ, networks)"], eval_episodes=2,
                                         eval_seed=30_000)).eval_return

    acc = EventAccumulator(glob.glob(f"runs/{runs[2].run_name}/events.out.tfevents.*")[0])
    acc.Reload()
    j0 = acc.Scalars("eval/validation_return")[0].value  # θ0's, at step 0
    assert validation_return(runs[0]) < j0 - 1.0  # the step ruins the MPC without the guard
    assert validation_return(runs[2]) >= j0 - 1e-4  # (float32 TensorBoard value)
    assert 1.0 in [e.value for e in acc.Scalars("eval/theta_put_back")]


RESUME_STOPS = {"mpc": 130, "mpc-param": 130, "mlp": 70}


@pytest.mark.parametrize("actor", list(RESUME_STOPS))
def test_resume_equals_the_uninterrupted_run(actor, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    options = dict(env="linear_system", seed=4, actor=actor, **{**TINY, "validation_episodes": 2})  # (mpc: the θ guard)
    full = mpc_sac.main(mpc_sac.Args(**options))
    stopped = mpc_sac.main(mpc_sac.Args(**options), stop_after=RESUME_STOPS[actor])
    assert stopped.interrupted and stopped.steps == RESUME_STOPS[actor]
    time.sleep(1.1)  # (a new second for the resumed run's TensorBoard event file)
    resumed = mpc_sac.main(mpc_sac.Args(resume=f"runs/{stopped.run_name}", seed=9))  # other options are ignored
    assert not resumed.interrupted and resumed.run_name == stopped.run_name
    np.testing.assert_allclose(list(resumed.theta.values()), list(full.theta.values()), rtol=1e-9, atol=0)
    assert resumed.evaluations == full.evaluations and resumed.episode_returns == full.episode_returns
    final = [torch.load(r.outputs["checkpoint (θ, networks)"], weights_only=True) for r in (resumed, full)]
    guard = [f["resume"].get("guard") for f in final]
    if actor != "mlp":  # the guard's state is resumed (in this tiny run it may put θ back to θ0 at step 160)
        assert guard[0]["best_return"] == guard[1]["best_return"] and guard[0]["reverts"] == guard[1]["reverts"]
        torch.testing.assert_close(guard[0]["best_parameters"], guard[1]["best_parameters"], rtol=0, atol=0)
    else:
        assert guard == [None, None]
    assert resumed.theta != resumed.theta_initial or not resumed.theta or guard[1]["reverts"] > 0
    for name in ("actor", "qf1", "qf2"):
        for key, value in final[1][name].items():
            torch.testing.assert_close(final[0][name][key], value, rtol=0, atol=0)
    torch.testing.assert_close(final[0]["resume"]["log_alpha"], final[1]["resume"]["log_alpha"], rtol=0, atol=0)
    assert final[1]["resume"]["log_alpha"].item() != pytest.approx(math.log(0.2))  # α was tuned
    for key in ("eval_return", "solves", "failures", "policy_gradients", "steps"):
        assert getattr(resumed, key) == getattr(full, key), key


# --- arguments and loading -------------------------------------------------------------------------

BAD = [
    (["--policy-lr", "0"], "--policy-lr must be > 0, got 0"),
    (["--q-lr", "-1"], "--q-lr must be > 0"),
    (["--alpha", "0"], "--alpha must be > 0"),
    (["--target-network-frequency", "0"], "--target-network-frequency must be ≥ 1"),
    (["--param-box-scale", "1"], "--param-box-scale must be > 1"),
    (["--param-net-hidden", "8", "0"], "--param-net-hidden must be sizes ≥ 1"),
    (["--batch-size", "0"], "--batch-size must be ≥ 1, got 0"),
    (["--theta-lr", "-1"], "--theta-lr must be > 0"),
    (["--tau", "0"], "--tau must be in (0, 1]"),
    (["--theta-bounds", "l=0.06,0.02"], "--theta-bounds 'l=0.06,0.02' must read name=lo,hi with lo ≤ hi"),
    (["--env", "linear_system", "--learn", "foo"], "error: --learn: unknown learnable parameters ['foo']"),
    (["--env", "linear_system", "--actor", "mpc-param", "--theta-bounds", "nonsense=0,1"],
     "--theta-bounds 'nonsense=0,1': no θ entry or group"),
    (["--env-kwargs", "n_mass"], "--env-kwargs 'n_mass' must read key=value"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_argument_exits_with_one_line_and_creates_nothing(argv, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as excinfo:
        mpc_sac.main(tyro.cli(mpc_sac.Args, args=argv))
    text = str(excinfo.value)
    assert message in text and "\n" not in text, text
    assert not (tmp_path / "runs").exists()


def test_actor_choice_is_checked_by_tyro(capsys):
    with pytest.raises(SystemExit) as excinfo:
        tyro.cli(mpc_sac.Args, args=["--actor", "mpc_param"])
    assert excinfo.value.code != 0


def test_budget_too_short_for_the_param_actor_warns(capsys, tmp_path, monkeypatch):
    mpc_sac.validate(mpc_sac.Args(env="linear_system", actor="mpc-param", total_timesteps=1000))
    assert "--total-timesteps 1000 ≤ --actor-starts 1500 + 1: the MPC-PARAM actor is never updated" in capsys.readouterr().err


class Hostile:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_hostile_pickle_and_foreign_models_are_rejected(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    marker = tmp_path / "pwned"
    hostile = tmp_path / "hostile.cleanrl_model"
    hostile.write_bytes(pickle.dumps({"script": mpc_sac.SCRIPT, "args": {}, "theta": {}, "actor": Hostile(marker)}))
    args = mpc_td3.with_task_defaults(mpc_td3.Args(env="linear_system", actor="mlp"))
    env = mpc_td3.make_env(args)
    td3_actor, _ = mpc_td3.build_actor(args, env)
    foreign = tmp_path / "td3.cleanrl_model"
    rl_common.save_model(str(foreign), mpc_td3.SCRIPT, args, td3_actor, qf1=mpc_td3.QNetwork(env))
    for path, pattern in [(hostile, r"not loaded.*tensors and plain values"),
                          (foreign, r"not a model of mpc_sac\.py, written by mpc_td3\.py"),
                          (tmp_path / "missing.cleanrl_model", r"no such file")]:
        with pytest.raises(SystemExit) as excinfo:
            mpc_sac.main(mpc_sac.Args(eval_model=str(path)))
        assert re.search(pattern, str(excinfo.value)) and "\n" not in str(excinfo.value), str(excinfo.value)
    assert not marker.exists() and not (tmp_path / "runs").exists()
    with pytest.raises(SystemExit, match="not a model of mpc_td3.py, written by mpc_sac.py"):
        sac_run = mpc_sac.main(mpc_sac.Args(env="linear_system", actor="mlp", **{**TINY, "total_timesteps": 60}))
        mpc_td3.main(mpc_td3.Args(eval_model=sac_run.outputs["checkpoint (θ, networks)"]))


def test_resume_of_a_checkpoint_from_before_the_options_keeps_sac_as_written(tmp_path, monkeypatch):
    """A run checkpointed before --entropy and --theta-optimizer existed trained with the squashed
    action's entropy and Adam; --resume continues it with those, not with today's defaults."""
    monkeypatch.chdir(tmp_path)
    stopped = mpc_sac.main(mpc_sac.Args(env="linear_system", seed=2, theta_optimizer="adam", **TINY), stop_after=120)
    path = f"runs/{stopped.run_name}/checkpoint.cleanrl_model"
    checkpoint = torch.load(path, weights_only=True)
    assert checkpoint["args"].pop("entropy") == "noise"
    assert checkpoint["args"].pop("theta_optimizer") == "adam"  # (linear_system's default today: shared-scale-adam)
    torch.save(checkpoint, path)  # the earlier layout: no entropy, no θ optimizer among the saved arguments
    mpc_sac.main(mpc_sac.Args(resume=f"runs/{stopped.run_name}"))
    resumed = torch.load(path, weights_only=True)
    assert resumed["args"]["entropy"] == rl_common.OPTIONS_BEFORE_THEY_EXISTED["entropy"] == "squashed"
    assert resumed["args"]["theta_optimizer"] == "adam"
    assert resumed["resume"]["optimizers"]["actor_optimizer"]["state"][0]["exp_avg_sq"].numel() > 1  # Adam's, per entry
