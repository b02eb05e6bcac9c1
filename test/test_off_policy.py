"""Off-policy equations and machinery (thesis eq. 3.6–3.11, 3.19–3.20) against
hand-computed values: targets, losses, target-network updates, exploration noise, the
replay buffer, step counting and faithful resume."""
import copy
import io
import math

import numpy as np
import pytest
import torch
from torch import nn

from cartpole_sim import tasks
from rl_agent import config as configs
from rl_agent.algorithms.registry import ALGORITHM_CLASSES
from rl_agent.algorithms.ddpg import DDPG, ddpg_target, soft_update
from rl_agent.algorithms.dqn import DQN, dqn_target, td_loss
from rl_agent.algorithms.noise import EpsilonGreedy, OrnsteinUhlenbeck
from rl_agent.algorithms.replay_buffer import ReplayBuffer
from rl_agent.intrinsic import ReadyRewards

torch.set_num_threads(1)


def small_config(algo, **overrides):
    base = {"batch_size": 16, "replay_storage_size": 1000, "hidden_shape": [16, 16]}
    return configs.override(configs.load(configs.DEFAULT_CONFIGS[algo]),
                            {**base, **overrides})


def fill(agent, count, seed=0):
    """``count`` random transitions (actions valid for the agent)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(count, 5))
    if isinstance(agent, DQN):
        actions = rng.integers(0, len(agent.voltages), count)
    else:
        actions = rng.uniform(-1, 1, (count, 1))
    agent.buffer.add(obs, actions, rng.normal(size=count), rng.normal(size=(count, 5)),
                     np.zeros(count), np.zeros(count))


# -- eq. 3.6 and 3.8: targets ------------------------------------------------------------------

def test_dqn_target_terminal_truncated_and_non_terminal_by_hand():
    rewards = torch.tensor([1.0, 2.0, 3.0])
    next_q = torch.tensor([[0.0, 5.0, -1.0],      # non-terminal: max 5
                           [9.0, 1.0, 2.0],       # terminal: no bootstrap
                           [-2.0, -3.0, 4.0]])    # truncated (time limit): bootstraps, max 4
    terminated = torch.tensor([0.0, 1.0, 0.0])
    y = dqn_target(rewards, next_q, terminated, gamma=0.9)
    np.testing.assert_allclose(y.numpy(), [1.0 + 0.9 * 5.0, 2.0, 3.0 + 0.9 * 4.0])


def test_double_dqn_target_values_the_online_argmax_with_the_target_network():
    next_q_target = torch.tensor([[1.0, 10.0, 3.0]])
    next_q_online = torch.tensor([[0.0, -1.0, 7.0]])     # online picks action 2
    y = dqn_target(torch.tensor([0.5]), next_q_target, torch.tensor([0.0]), 0.5, next_q_online)
    assert float(y) == pytest.approx(0.5 + 0.5 * 3.0)


def test_ddpg_target_by_hand():
    y = ddpg_target(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 10.0, -4.0]),
                    torch.tensor([0.0, 1.0, 0.0]), gamma=0.99)
    np.testing.assert_allclose(y.numpy(), [1.0 + 9.9, 2.0, 3.0 - 3.96], rtol=1e-6)


def test_dqn_update_uses_the_buffers_termination_not_truncation():
    """A full update's target equals eq. 3.6 with the batch's own terminated column."""
    agent = DQN(small_config("dqn", gamma=0.5), 5, seed=0)
    fill(agent, 40)
    agent.buffer.terminated[::2] = 1.0          # half the rows end truly …
    agent.buffer.truncated[1::2] = 1.0          # … the others at the time limit
    batch = agent.buffer.sample(16, agent.generator)
    with torch.no_grad():
        expected = batch.rewards + 0.5 * (1 - batch.terminated) * agent.q_target(
            batch.next_obs).max(1).values
        q = agent.q(batch.obs).gather(1, batch.actions[:, None]).squeeze(1)
    statistics = agent.update(batch, batch.rewards)
    assert statistics["loss"] == pytest.approx(float(((expected - q) ** 2).mean()), rel=1e-5)


def test_td_loss_mse_and_clipped_error_by_hand():
    q, y = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.5, 3.0, -2.0])
    assert float(td_loss(q, y, "MSE")) == pytest.approx((0.25 + 9.0 + 4.0) / 3)
    assert float(td_loss(q, y, "clipped")) == pytest.approx((0.25 + 1.0 + 1.0) / 3)
    q.requires_grad_(True)
    td_loss(q, y, "clipped").backward()
    np.testing.assert_allclose(q.grad.numpy(), [-1.0 / 3, 0.0, 0.0])   # outliers: no gradient


# -- target networks ---------------------------------------------------------------------------

def _same(a, b):
    return all(torch.equal(p, q)
               for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def test_dqn_hard_target_copy_every_c_steps_counted_over_all_plants():
    agent = DQN(small_config("dqn", steps_between_updates=1,
                             steps_between_frozen_network_updates=7), 5, seed=0)
    fill(agent, 100)
    frozen = copy.deepcopy(agent.q_target)
    copies = []
    for step in range(1, 23):
        agent.learn(1, [])
        if _same(agent.q_target, agent.q):
            copies.append(step)
            assert not _same(agent.q_target, frozen)
            frozen = copy.deepcopy(agent.q_target)
        else:
            assert _same(agent.q_target, frozen), f"target moved at step {step}"
    assert copies == [7, 14, 21] and agent.updates == 22
    agent.learn(3, [])            # one batched step of 3 plants: steps 23, 24, 25
    assert _same(agent.q_target, frozen) and not _same(agent.q_target, agent.q)
    agent.learn(3, [])            # 26, 27, 28: the copy follows step 28's update
    assert agent.steps == 28 and _same(agent.q_target, agent.q)
    copied = copy.deepcopy(agent.q_target)
    agent.learn(1, [])            # 29: the online network moves on, the target stays
    assert _same(agent.q_target, copied) and not _same(agent.q_target, agent.q)


def test_updates_every_k_steps_over_all_plants_once_the_buffer_holds_a_batch():
    agent = DQN(small_config("dqn", steps_between_updates=10, batch_size=50), 5, seed=0)
    env = tasks.VecTaskEnv("CartpoleStabShort-v0", 3, seed=0)
    total = 0
    for _ in range(3):
        result = agent.run_epoch(env)
        total += result.samples
        assert len(result.episode_returns) == 3 and result.samples == result.episode_lengths.sum()
    assert agent.steps == total == len(agent.buffer)
    # the steps at which an update was due but fewer than 50 transitions were stored
    assert agent.updates == total // 10 - 4        # steps 10…40 come before row 50


def test_ddpg_soft_update_by_hand():
    source, target = nn.Linear(2, 1), nn.Linear(2, 1)
    with torch.no_grad():
        source.weight.copy_(torch.tensor([[1.0, 2.0]]))
        source.bias.fill_(10.0)
        target.weight.copy_(torch.tensor([[0.0, -2.0]]))
        target.bias.fill_(0.0)
    soft_update(list(target.parameters()), list(source.parameters()), tau=0.1)
    np.testing.assert_allclose(target.weight.detach().numpy(), [[0.1, -1.6]], rtol=1e-6)
    np.testing.assert_allclose(target.bias.detach().numpy(), [1.0], rtol=1e-6)
    assert source.weight.tolist() == [[1.0, 2.0]]           # the source is untouched


def test_ddpg_update_moves_targets_by_tau_and_the_actor_up_the_critic():
    agent = DDPG(small_config("ddpg", target_network_update_factor=0.25), 5, seed=0)
    fill(agent, 100)
    before_actor, before_target = copy.deepcopy(agent.actor), copy.deepcopy(agent.actor_target)
    batch = agent.buffer.sample(16, agent.generator)
    agent.update(batch, batch.rewards)
    for p_new, p_old, p_target_old, p_target in zip(
            agent.actor.parameters(), before_actor.parameters(),
            before_target.parameters(), agent.actor_target.parameters()):
        expected = 0.75 * p_target_old + 0.25 * p_new      # eq. 3.11 with the updated actor
        torch.testing.assert_close(p_target, expected)
    assert not _same(agent.actor, before_actor)


# -- exploration -------------------------------------------------------------------------------

def test_epsilon_greedy_matches_figure_3_2_and_decays_per_episode():
    generator = torch.Generator().manual_seed(0)
    greedy = torch.full((200_000,), 2)
    chosen = EpsilonGreedy(0.2).select(greedy, 5, generator)
    shares = np.bincount(chosen.numpy(), minlength=5) / len(chosen)
    np.testing.assert_allclose(shares, [0.05, 0.05, 0.8, 0.05, 0.05], atol=0.004)
    schedule = EpsilonGreedy(0.5, decay=0.5, minimum=0.1)
    schedule.episodes_finished(2)
    assert schedule.epsilon == pytest.approx(0.125)
    schedule.episodes_finished(1)
    assert schedule.epsilon == pytest.approx(0.1)


def test_ornstein_uhlenbeck_mean_reversion_and_stationary_variance():
    """Exact discretisation, Δt = 1: from X(0) = a, E[X_k] = μ + (a − μ) e^{−θk} and
    Var[X_k] = σ²/(2θ) (1 − e^{−2θk}) → σ²/(2θ). 20000 independent processes."""
    theta, sigma, start, n = 0.15, 0.2, 1.0, 20_000
    noise = OrnsteinUhlenbeck(n, theta, sigma, start=start)
    generator = torch.Generator().manual_seed(0)
    stationary = sigma ** 2 / (2 * theta)
    assert noise.stationary_variance == pytest.approx(stationary)
    for k in range(1, 61):
        x = noise.sample(generator).numpy()
        if k in (1, 5, 20, 60):
            mean = start * math.exp(-theta * k)
            variance = stationary * (1 - math.exp(-2 * theta * k))
            assert abs(x.mean() - mean) < 4 * math.sqrt(variance / n), k
            assert x.var() == pytest.approx(variance, rel=0.05), k
    assert x.var() == pytest.approx(stationary, rel=0.05)
    noise.reset(np.arange(n) < 10)
    assert (noise.x[:10] == start).all() and (noise.x[10:] != start).all()


def test_ornstein_uhlenbeck_time_average_of_one_process():
    """One long path: its time variance is the stationary σ²/(2θ) and its lag-1
    autocorrelation e^{−θ}."""
    noise = OrnsteinUhlenbeck(1, 0.15, 0.2)
    generator = torch.Generator().manual_seed(1)
    path = np.array([float(noise.sample(generator)) for _ in range(100_000)])[1000:]
    assert path.var() == pytest.approx(0.2 ** 2 / 0.3, rel=0.05)
    assert np.corrcoef(path[:-1], path[1:])[0, 1] == pytest.approx(math.exp(-0.15), abs=0.01)


# -- replay buffer -----------------------------------------------------------------------------

def test_buffer_wraps_around_and_keeps_the_newest():
    buffer = ReplayBuffer(5, 2, action_shape=(), action_dtype=np.int64)

    def rows(start, count):
        values = np.arange(start, start + count, dtype=float)
        return (np.stack([values, -values], 1), values.astype(int), values,
                np.stack([values + 0.5, values], 1), values % 2 == 0, values % 3 == 0)
    buffer.add(*rows(0, 3))
    assert (len(buffer), buffer.position) == (3, 3)
    buffer.add(*rows(3, 4))                    # 3, 4 fill rows 3-4; 5, 6 overwrite rows 0-1
    assert (len(buffer), buffer.position) == (5, 2)
    np.testing.assert_array_equal(buffer.rewards, [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buffer.actions, [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buffer.obs[:, 1], [-5, -6, -2, -3, -4])
    np.testing.assert_array_equal(buffer.next_obs[:, 0], [5.5, 6.5, 2.5, 3.5, 4.5])
    np.testing.assert_array_equal(buffer.terminated, [0, 1, 1, 0, 1])
    np.testing.assert_array_equal(buffer.truncated, [0, 1, 0, 1, 0])
    buffer.add(*rows(7, 6))                    # more than the capacity at once: the last 5
    np.testing.assert_array_equal(np.sort(buffer.rewards), [8, 9, 10, 11, 12])


def test_buffer_samples_uniformly_from_filled_rows_with_the_given_generator():
    buffer = ReplayBuffer(100, 1, action_shape=(1,))
    buffer.add(np.zeros((10, 1)), np.zeros((10, 1)), np.arange(10), np.zeros((10, 1)),
               np.zeros(10), np.zeros(10))
    batch = buffer.sample(50_000, torch.Generator().manual_seed(3))
    assert batch.rewards.dtype == torch.float32 and batch.obs.shape == (50_000, 1)
    counts = np.bincount(batch.rewards.numpy().astype(int), minlength=10)
    assert counts.sum() == 50_000 and len(counts) == 10          # never an empty row
    np.testing.assert_allclose(counts / 50_000, 0.1, atol=0.006)
    np.testing.assert_array_equal(batch.indices.numpy(), batch.rewards.numpy())
    again = buffer.sample(20, torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(again.indices.numpy(), batch.indices[:20].numpy())


def test_episodes_store_termination_and_truncation_separately():
    agent = DQN(small_config("dqn"), 5, seed=0)
    result = agent.run_epoch(tasks.VecTaskEnv("CartpoleStabShort-v0", 3, seed=0))
    n = len(agent.buffer)
    assert agent.buffer.terminated[:n].sum() == 3 and agent.buffer.truncated[:n].sum() == 0
    ddpg = DDPG(small_config("ddpg"), 3, seed=0)
    result = ddpg.run_epoch(tasks.VecTaskEnv("Pendulum-v0", 2, seed=0))
    assert result.samples == 400 and list(result.episode_lengths) == [200, 200]
    n = len(ddpg.buffer)
    assert ddpg.buffer.terminated[:n].sum() == 0 and ddpg.buffer.truncated[:n].sum() == 2


# -- acting -------------------------------------------------------------------------------------

def test_dqn_acts_greedily_when_deterministic_and_with_thesis_voltages():
    agent = DQN(configs.load("dqnswingupRARE"), 5, seed=0)
    obs = np.random.default_rng(0).normal(size=(64, 5))
    with torch.no_grad():
        best = agent.q(torch.as_tensor(obs, dtype=torch.float32)).argmax(1).numpy()
    np.testing.assert_array_equal(agent.act_deterministic(obs)[:, 0],
                                  np.array([-5.0, -1.0, 0.0, 1.0, 5.0])[best])
    agent.exploration.epsilon = 0.0
    np.testing.assert_array_equal(agent.act(obs), agent.act_deterministic(obs))


def test_ddpg_actions_lie_in_the_action_space():
    agent = DDPG(small_config("ddpg", action_space=[-3.0, 1.0], ou_sigma=2.0), 5, seed=0)
    obs = np.random.default_rng(0).normal(size=(500, 5))
    agent.start_episodes(np.ones(500, dtype=bool))
    stored, volts = agent.explore(obs)
    assert stored.shape == (500, 1) and np.abs(stored).max() <= 1.0
    np.testing.assert_allclose(volts, -1.0 + 2.0 * stored[:, 0])
    assert volts.min() == -3.0 and volts.max() == 1.0             # large noise: clipped
    deterministic = agent.act_deterministic(obs)
    assert deterministic.shape == (500, 1) and (-3 < deterministic).all() and \
        (deterministic < 1).all()


def test_update_rewards_is_the_one_place_rewards_come_from():
    class Shifted(DQN):
        def update_rewards(self, batch, pending=None):
            self.seen = batch.rewards
            return batch.rewards + 1000.0

    agent = Shifted(small_config("dqn", steps_between_updates=1), 5, seed=0)
    fill(agent, 50)
    targets = []
    original = agent.update
    agent.update = lambda batch, rewards: targets.append(rewards - batch.rewards) or \
        original(batch, rewards)
    agent.learn(2, [])
    assert len(targets) == 2 and all(torch.allclose(t, torch.tensor(1000.0)) for t in targets)


class FakeIntrinsic:
    """An intrinsic source (rl_agent.intrinsic API) with R_im = 1 and C = 0.5."""

    def __init__(self):
        self.calls, self.loaded = [], None

    def request(self, obs, actions, next_obs, r_ex):
        self.calls.append((obs, actions, next_obs, r_ex))
        return ReadyRewards((np.ones(len(r_ex)), r_ex + 0.5, 0.5))

    def augment(self, obs, actions, next_obs, r_ex):
        return self.request(obs, actions, next_obs, r_ex).result()

    def state_dict(self):
        return {"calls": torch.tensor(len(self.calls))}

    def load_state_dict(self, state):
        self.loaded = int(state["calls"])


@pytest.mark.parametrize("algo", ["dqn", "ddpg"])
def test_an_intrinsic_source_augments_every_update_batch_with_applied_voltages(algo):
    source = FakeIntrinsic()
    agent = ALGORITHM_CLASSES[algo](small_config(algo, steps_between_updates=1), 5, 1,
                                    seed=0, intrinsic=source)
    fill(agent, 50)
    seen = []
    original = agent.update
    agent.update = lambda batch, rewards: seen.append((batch, rewards)) or original(batch,
                                                                                    rewards)
    statistics = []
    agent.learn(3, statistics)
    # each update's batch is asked for right after the previous update: 3 used, 1 prepared
    assert len(seen) == 3 and len(source.calls) == 4
    assert agent._prepared is not None
    for (obs, actions, next_obs, r_ex), (batch, rewards) in zip(source.calls, seen):
        np.testing.assert_allclose(obs, batch.obs.numpy())
        np.testing.assert_allclose(rewards.numpy(), batch.rewards.numpy() + 0.5, rtol=1e-6)
        expected = (agent.voltages[batch.actions.numpy()][:, None] if algo == "dqn"
                    else 5.0 * batch.actions.numpy())           # ±5 V action_space
        assert actions.shape == (16, 1)
        np.testing.assert_allclose(actions, expected, rtol=1e-6)
    summary = agent._statistics(statistics)
    assert (summary["r_im_mean"], summary["intrinsic_scale"]) == (1.0, 0.5)
    state = agent.state_dict()
    assert int(state["intrinsic"]["calls"]) == 4
    fresh = ALGORITHM_CLASSES[algo](small_config(algo), 5, 1, intrinsic=FakeIntrinsic())
    fresh.load_state_dict(state)
    assert fresh.intrinsic.loaded == 4


@pytest.mark.parametrize("algo", ["dqn", "ddpg"])
def test_an_epoch_uses_each_prepared_batch_next_and_leaves_nothing_pending(algo):
    source = FakeIntrinsic()
    env = tasks.VecTaskEnv("CartpoleStabShort-v0", 2, seed=0)
    agent = ALGORITHM_CLASSES[algo](small_config(algo, steps_between_updates=2),
                                    env.spec.observation_size, 1, seed=0, intrinsic=source)
    used = []
    original = agent.update
    agent.update = lambda batch, rewards: used.append(batch.obs.clone()) or original(batch,
                                                                                     rewards)
    result = agent.run_epoch(env)
    assert agent._prepared is None and result.statistics["updates"] == len(used) > 0
    # the first update drew its own batch, every later one the batch asked for after the
    # update before it; the batch prepared after the last update was answered, not used
    assert len(source.calls) == len(used) + 1
    for (obs, *_), batch_obs in zip(source.calls, used):
        np.testing.assert_array_equal(obs, batch_obs.numpy())


# -- checkpoints and resume ----------------------------------------------------------------------

@pytest.mark.parametrize("algo, task", [("dqn", "CartpoleStabShort-v0"),
                                        ("ddpg", "Pendulum-v0")])
def test_resume_from_a_weights_only_checkpoint_continues_identically(algo, task):
    config = small_config(algo, steps_between_updates=5, epsilon_decay=0.9) if algo == "dqn" \
        else small_config(algo, steps_between_updates=5, action_space=[-2.0, 2.0])
    env = tasks.VecTaskEnv(task, 2, seed=4)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=4)
    for _ in range(2):
        agent.run_epoch(env)
    handle = io.BytesIO()
    torch.save({"agent": agent.state_dict(), "env": env.random_state()}, handle)
    handle.seek(0)
    state = torch.load(handle, weights_only=True)
    resumed = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=99)
    resumed.load_state_dict(state["agent"])
    resumed_env = tasks.VecTaskEnv(task, 2, seed=99)
    resumed_env.set_random_state(state["env"])
    for _ in range(2):
        a, b = agent.run_epoch(env), resumed.run_epoch(resumed_env)
        np.testing.assert_array_equal(a.episode_returns, b.episode_returns)
        assert a.statistics == b.statistics and a.statistics["updates"] > 0
    assert (agent.steps, agent.updates) == (resumed.steps, resumed.updates)


def test_thesis_configs_build_both_agents_and_are_registered():
    assert {"dqn", "ddpg"} <= set(ALGORITHM_CLASSES)
    dqn = ALGORITHM_CLASSES["dqn"](configs.load("dqnswingupRARE"), 5, 1)
    assert dqn.buffer.capacity == 50000 and dqn.q[-1].out_features == 5
    ddpg = ALGORITHM_CLASSES["ddpg"](configs.load("ddpgswingupRARE"), 5, 1)
    assert (ddpg.action_centre, ddpg.action_half_range) == (0.0, 5.0)
    assert isinstance(ddpg.actor[-1], nn.Tanh)


def test_resuming_a_checkpoint_of_other_networks_is_a_clear_error(tmp_path):
    """An old run directory whose networks differ from this version's (another hidden
    size) is refused with the file and the mismatch named, not a traceback."""
    from rl_agent.run_dir import RunDir, RunDirError
    from rl_agent.trainer import Trainer
    env = tasks.VecTaskEnv("CartpoleStabShort-v0", 1, seed=0)
    run_dir = RunDir(str(tmp_path / "run"))
    run_dir.describe({"algo": "dqn"})
    old = ALGORITHM_CLASSES["dqn"](small_config("dqn", hidden_shape=[8]), 5, 1)
    Trainer(old, env, run_dir, 1, progress=lambda line: None).run()
    new = ALGORITHM_CLASSES["dqn"](small_config("dqn", hidden_shape=[16]), 5, 1)
    with pytest.raises(RunDirError, match=r"checkpoint\.pt: the checkpoint does not fit "
                                          r"this run's networks \(agent\.q\.0\.weight is a "
                                          r"torch\.float32 tensor of shape \(8, 5\); this "
                                          r"run's networks expect torch\.float32 of shape "
                                          r"\(16, 5\)\)"):
        Trainer(new, env, run_dir, 2, progress=lambda line: None).run()


# -- the written-out gradients are the textbook update's (autograd, torch.optim.Adam) --------

def _textbook_dqn_update(q, q_target, optimizer, batch, cfg):
    with torch.no_grad():
        y = dqn_target(batch.rewards, q_target(batch.next_obs), batch.terminated, cfg["gamma"])
    taken = q(batch.obs).gather(1, batch.actions[:, None]).squeeze(1)
    loss = td_loss(taken, y, cfg["criterion"])
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def _textbook_ddpg_update(nets, optimizers, batch, cfg):
    actor, critic, actor_target, critic_target = nets
    with torch.no_grad():
        y = ddpg_target(batch.rewards, critic_target(batch.next_obs, actor_target(
            batch.next_obs)), batch.terminated, cfg["gamma"])
    critic_loss = ((y - critic(batch.obs, batch.actions)) ** 2).mean()
    optimizers[1].zero_grad()
    critic_loss.backward()
    optimizers[1].step()
    actor_loss = -critic(batch.obs, actor(batch.obs)).mean()
    optimizers[0].zero_grad()
    actor_loss.backward()
    optimizers[0].step()
    with torch.no_grad():
        for target, source in ((critic_target, critic), (actor_target, actor)):
            for theta_target, theta in zip(target.parameters(), source.parameters()):
                theta_target.lerp_(theta, cfg["target_network_update_factor"])
    return float(critic_loss.detach()), float(actor_loss.detach())


@pytest.mark.parametrize("algo, criterion", [("dqn", "MSE"), ("dqn", "clipped"),
                                             ("ddpg", None)])
def test_updates_equal_the_textbook_autograd_update(algo, criterion):
    """30 updates of the agent (gradients by MLP.backward, FusedAdam) and of a textbook copy
    (autograd, torch.optim.Adam) on the same batches: the same losses and networks."""
    overrides = {"hidden_shape": [32, 32]} | ({"criterion": criterion} if criterion else {})
    agent = ALGORITHM_CLASSES[algo](small_config(algo, **overrides), 5, seed=3)
    fill(agent, 500)
    cfg = agent.config
    if algo == "dqn":
        nets = [copy.deepcopy(agent.q), copy.deepcopy(agent.q_target)]
        optimizers = [torch.optim.Adam(nets[0].parameters(), lr=cfg["l_rate"])]
    else:
        nets = [copy.deepcopy(m) for m in (agent.actor, agent.critic, agent.actor_target,
                                           agent.critic_target)]
        optimizers = [torch.optim.Adam(nets[0].parameters(), lr=cfg["l_rate_actor"]),
                      torch.optim.Adam(nets[1].parameters(), lr=cfg["l_rate_critic"])]
    for _ in range(30):
        batch = agent.buffer.sample(cfg["batch_size"], agent.generator)
        statistics = agent.update(batch, batch.rewards)
        if algo == "dqn":
            losses = [statistics["loss"]], [_textbook_dqn_update(*nets, optimizers[0], batch,
                                                                 cfg)]
        else:
            losses = ([statistics["critic_loss"], statistics["actor_loss"]],
                      list(_textbook_ddpg_update(nets, optimizers, batch, cfg)))
        assert losses[0] == pytest.approx(losses[1], rel=1e-5, abs=1e-6)
    ours = agent.modules()
    for name, net in zip(("q", "q_target") if algo == "dqn" else
                         ("actor", "critic", "actor_target", "critic_target"), nets):
        for mine, theirs in zip(ours[name].parameters(), net.parameters()):
            torch.testing.assert_close(mine, theirs, rtol=1e-4, atol=1e-6)
