"""On-policy equations (thesis eq. 3.12–3.18) against hand-computed values."""
import numpy as np
import pytest
import torch

from rl_agent import config as configs
from rl_agent.algorithms.advantages import gae
from rl_agent.algorithms.networks import GaussianPolicy, flat_parameters, gaussian_kl
from rl_agent.algorithms.ppo import PPO, clipped_surrogate
from rl_agent.algorithms.trpo import TRPO, conjugate_gradient, fisher_vector_product

torch.set_num_threads(1)


def test_gae_by_hand_with_termination_and_truncation():
    """Two episodes: [r0, r1] ends terminated; [r2, r3] ends truncated (bootstrap V(s4'))."""
    gamma, lam = 0.9, 0.5
    rewards = [1.0, 2.0, 3.0, 4.0]
    values = [0.5, 1.0, 1.5, 2.0]
    next_values = [1.0, 7.0, 2.0, 10.0]       # V(s_{t+1}); 7.0 is a terminal state's, unused
    terminated = [False, True, False, False]
    episode_end = [False, True, False, True]
    advantages, returns = gae(rewards, values, next_values, terminated, episode_end, gamma, lam)
    d1 = 2.0 - 1.0                             # terminal: δ = r − V(s)
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    d3 = 4.0 + 0.9 * 10.0 - 2.0                # truncated: bootstrap from the final obs
    d2 = 3.0 + 0.9 * 2.0 - 1.5
    expected = [d0 + 0.45 * d1, d1, d2 + 0.45 * d3, d3]
    np.testing.assert_allclose(advantages, expected)
    np.testing.assert_allclose(returns, np.array(expected) + values)


def test_gae_lambda_one_gives_discounted_returns_minus_value():
    rewards = np.array([1.0, 1.0, 1.0])
    advantages, returns = gae(rewards, np.zeros(3), np.zeros(3), [False, False, True],
                              [False, False, True], 0.5, 1.0)
    np.testing.assert_allclose(returns, [1.75, 1.5, 1.0])


def test_conjugate_gradient_solves_a_known_spd_system():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6))
    h = torch.tensor(m @ m.T + 6 * np.eye(6))
    b = torch.tensor(rng.normal(size=6))
    x = conjugate_gradient(lambda v: h @ v, b, iterations=6)
    np.testing.assert_allclose(x.numpy(), np.linalg.solve(h.numpy(), b.numpy()), rtol=1e-8)


def test_fisher_vector_product_equals_explicit_kl_hessian_product():
    torch.manual_seed(0)
    policy = GaussianPolicy(3, 2, [4], "Tanh").double()
    obs = torch.randn(20, 3, dtype=torch.float64)
    with torch.no_grad():
        mean_old, log_std_old = policy(obs)
    theta0 = flat_parameters(policy).clone()
    names_shapes = [(n, p.shape) for n, p in policy.named_parameters()]

    def kl_of(flat):
        params, offset = {}, 0
        for name, shape in names_shapes:
            size = int(np.prod(shape))
            params[name] = flat[offset:offset + size].view(shape)
            offset += size
        mean, log_std = torch.func.functional_call(policy, params, (obs,))
        return gaussian_kl(mean_old, log_std_old, mean, log_std).mean()

    hessian = torch.autograd.functional.hessian(kl_of, theta0)
    vector = torch.randn(theta0.numel(), dtype=torch.float64)

    def mean_kl():
        mean, log_std = policy(obs)
        return gaussian_kl(mean_old, log_std_old, mean, log_std).mean()

    product = fisher_vector_product(mean_kl, policy, vector, damping=0.1)
    np.testing.assert_allclose(product.numpy(), (hessian @ vector + 0.1 * vector).numpy(),
                               rtol=1e-8, atol=1e-10)


def _synthetic_batch(seed=0, n=256):
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 5, generator=generator)
    actions = torch.randn(n, 1, generator=generator)
    advantages = torch.randn(n, generator=generator)
    return obs, actions, advantages


@pytest.mark.parametrize("delta", [0.01, 0.001])
def test_trpo_step_respects_the_kl_bound(delta):
    cfg = configs.override(configs.load("trpoSwingup"), {"delta": delta})
    agent = TRPO(cfg, 5, 1, seed=1)
    obs, actions, advantages = _synthetic_batch()
    with torch.no_grad():
        mean_old, log_std_old = agent.policy(obs)
        old_log_probs = agent.policy.log_prob(obs, actions)
    before = flat_parameters(agent.policy).clone()
    statistics = agent.update_policy(obs, actions, old_log_probs, advantages)
    with torch.no_grad():
        mean, log_std = agent.policy(obs)
        kl = float(gaussian_kl(mean_old, log_std_old, mean, log_std).mean())
    assert not torch.equal(before, flat_parameters(agent.policy))      # it moved
    assert 0.0 < kl <= delta and kl == pytest.approx(statistics["kl"], rel=1e-5)
    assert statistics["surrogate_gain"] > 0
    assert kl > 0.1 * delta        # a full natural step lands near the bound, not far inside


def test_ppo_clipped_objective_on_hand_made_ratios():
    ratio = torch.tensor([0.5, 0.95, 1.05, 1.5, 0.5, 1.5])
    advantages = torch.tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
    expected = [0.5,   # A > 0, ratio below: unclipped (min picks ratio·A)
                0.95, 1.05,
                1.1,   # A > 0, ratio above 1 + ε: clipped
                -0.9,  # A < 0, ratio below 1 − ε: clipped
                -1.5]  # A < 0, ratio above: unclipped
    np.testing.assert_allclose(clipped_surrogate(ratio, advantages, 0.1).numpy(), expected,
                               rtol=1e-6)


def test_ppo_update_moves_policy_towards_positive_advantages():
    agent = PPO(configs.load("ppoSwingupNormal3"), 5, 1, seed=0)
    obs, actions, advantages = _synthetic_batch()
    old = agent.policy.log_prob(obs, actions).detach()
    agent.update_policy(obs, actions, old, advantages)
    gain = ((agent.policy.log_prob(obs, actions).detach() - old) * advantages).mean()
    assert gain > 0


@pytest.mark.parametrize("body, message", [
    ("  eps_pp0: 0.2\n", r"bad.yaml:mine: unknown key 'eps_pp0'.*did you mean 'eps_ppo'"),
    ("  gamma: high\n", "key 'gamma' must be a number"),
    ("  activation_actor: relu\n", "ReLU, Tanh, Hardtanh"),
    ("  gamma: 0.9\n  gamma: 0.8\n", "duplicated key 'gamma'"),
    ("  actor_shape: [64, 6.5]\n", "list of integers"),
])
def test_config_file_errors_name_file_key_and_choices(tmp_path, body, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text("mine:\n  algorithm: ppo\n" + body)
    with pytest.raises(configs.ConfigError, match=message):
        configs.load(str(bad))


def test_config_name_and_override_errors():
    with pytest.raises(configs.ConfigError, match="no config named 'ppoNope'.*ppoSwingupNormal3"):
        configs.load("ppoNope")
    with pytest.raises(configs.ConfigError, match="key 'delta' must be a number"):
        configs.override(configs.load("trpoSwingup"), {"delta": "small"})


def test_thesis_configs_load_with_their_own_values():
    ppo = configs.load("ppoSwingupNormal3")
    assert (ppo["eps_ppo"], ppo["policy_epochs"], ppo["mini_batch_size"]) == (0.1, 4, 64)
    trpo = configs.load("trpoSwingup")
    assert (trpo["delta"], trpo["alpha"], trpo["max_j"], trpo["damping"]) == (0.01, 0.8, 10, 0.01)
    assert configs.load("dqnswingupRARE")["actions"] == [-5.0, -1.0, 0.0, 1.0, 5.0]
    assert configs.load("ddpgswingupRARE")["target_network_update_factor"] == 0.001
