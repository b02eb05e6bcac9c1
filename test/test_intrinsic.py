"""Intrinsic rewards (thesis eq. 4.1–4.4), ROS-free."""
import copy
import math

import numpy as np
import pytest
import torch

from intrinsic_reward import methods
from intrinsic_reward.methods import (IntrinsicRewarder, PredictionError, RunningNormaliser,
                                      Surprisal, combine, scale_at)

torch.set_num_threads(1)


def _linear_system_batch(rng, n=256):
    """A deterministic system s′ = A s + B a (what Prediction Error assumes, §4.2)."""
    a_matrix = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.1, 0.0, 0.95]])
    b_matrix = np.array([[0.5], [0.0], [-0.3]])
    obs = rng.uniform(-1, 1, (n, 3))
    actions = rng.uniform(-1, 1, (n, 1))
    return obs, actions, obs @ a_matrix.T + actions @ b_matrix.T


def test_prediction_error_baseline_makes_the_smallest_reward_exactly_zero():
    rng = np.random.default_rng(0)
    method = PredictionError(3, 1, seed=0)
    for _ in range(5):
        rewards = method.rewards(*_linear_system_batch(rng))
        assert rewards.min() == 0.0 and np.all(rewards >= 0.0) and rewards.max() > 0.0


def test_prediction_error_falls_towards_zero_on_a_deterministic_system():
    rng = np.random.default_rng(1)
    method = PredictionError(3, 1, seed=0, model_epochs=2)
    means = [method.rewards(*_linear_system_batch(rng)).mean() for _ in range(150)]
    assert np.mean(means[-10:]) < 0.02 * np.mean(means[:3])       # measured ~0.3 %


def test_prediction_error_is_eq_4_2():
    """R_im = (1/N_s) Σ clip(s′_Φ − s′, −1, 1)² minus the batch minimum, by hand."""
    method = PredictionError(2, 1, seed=0, lr=0.0)                 # no learning: Φ fixed
    obs = np.array([[0.0, 0.0], [1.0, -1.0], [0.5, 0.5]])
    actions = np.array([[0.0], [1.0], [-1.0]])
    next_obs = np.array([[3.0, 0.0], [1.2, -1.0], [0.5, -0.25]])
    with torch.no_grad():
        predicted = method.model(*[torch.tensor(a, dtype=torch.float32)
                                   for a in (obs, actions)]).double().numpy()
    error = (np.clip(predicted - next_obs, -1, 1) ** 2).mean(axis=1)
    np.testing.assert_allclose(method.rewards(obs, actions, next_obs), error - error.min(),
                               rtol=1e-5, atol=1e-7)


def test_surprisal_equals_the_closed_form_log_likelihood_difference():
    """Φ starts as the identity (the residual net zeroed) with σ_Φ = 1, so before the update
    log P = Σ_d [−(s′−s)²/2 − ½ log 2π]; after it, the closed form with Φ′ and σ′."""
    method = Surprisal(2, 1, seed=0)
    for parameter in method.model.net.parameters():
        torch.nn.init.zeros_(parameter)
    obs = np.array([[0.0, 1.0], [0.5, -0.5], [1.0, 0.0]])
    actions = np.array([[1.0], [0.0], [-1.0]])
    next_obs = np.array([[0.3, 0.8], [0.5, -0.2], [0.6, 0.1]])
    before = (-(next_obs - obs) ** 2 / 2 - 0.5 * math.log(2 * math.pi)).sum(axis=1)
    rewards = method.rewards(obs, actions, next_obs)
    with torch.no_grad():
        mean = method.model(*[torch.tensor(a, dtype=torch.float32)
                              for a in (obs, actions)]).double().numpy()
        log_std = method.model.log_std.double().numpy()
    after = (-(next_obs - mean) ** 2 / (2 * np.exp(2 * log_std)) - log_std
             - 0.5 * math.log(2 * math.pi)).sum(axis=1)
    np.testing.assert_allclose(rewards, after - before, rtol=1e-4, atol=1e-6)
    assert np.all(rewards > 0)       # one step of NLL descent raised every likelihood here


def test_surprisal_rewards_novel_transitions_more_than_familiar_ones():
    """After learning the system, a batch from changed dynamics brings more learning
    progress than one more batch of the familiar system (both from the same model)."""
    rng = np.random.default_rng(2)
    method = Surprisal(3, 1, seed=0, model_epochs=2)
    for _ in range(100):
        method.rewards(*_linear_system_batch(rng))
    obs, actions, next_obs = _linear_system_batch(rng)
    twin = Surprisal(3, 1, seed=0, model_epochs=2)
    twin.load_state_dict(method.state_dict())
    familiar = method.rewards(obs, actions, next_obs).mean()
    novel = twin.rewards(obs, actions, next_obs + 0.5 * actions).mean()
    assert novel > 3 * familiar > 0      # measured 4.0× (3.5–4.0× over rng seeds 2–6)


def test_combination_eq_4_1_and_decay():
    np.testing.assert_allclose(combine([1.0, 2.0], [0.5, 0.0], 0.2), [1.1, 2.0])
    assert scale_at(0.5, 0.9, 0) == 0.5 and scale_at(0.5, 0.9, 2) == pytest.approx(0.405)


def test_running_normaliser_divides_by_the_running_std():
    rng = np.random.default_rng(3)
    first, second = rng.normal(3.0, 2.0, 500), rng.normal(3.0, 2.0, 700)
    normaliser = RunningNormaliser()
    normaliser(first)
    out = normaliser(second)
    std = np.concatenate([first, second]).std()
    np.testing.assert_allclose(out, second / std, rtol=1e-10)


def test_rewarder_is_seeded_and_checkpointable():
    rng = np.random.default_rng(4)
    batches = [_linear_system_batch(rng, 64) for _ in range(4)]
    r_ex = np.ones(64)

    def run(rewarder, chunk):
        return [rewarder(*b, r_ex, 0.5)[1] for b in chunk]

    whole = IntrinsicRewarder("surprisal", 3, 1, seed=7, normalise=True)
    reference = run(whole, batches)
    first = IntrinsicRewarder("surprisal", 3, 1, seed=7, normalise=True)
    head = run(first, batches[:2])
    resumed = IntrinsicRewarder("surprisal", 3, 1, seed=99, normalise=True)
    resumed.load_state_dict(first.state_dict())
    for expected, got in zip(reference, head + run(resumed, batches[2:])):
        np.testing.assert_array_equal(expected, got)


def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(ValueError, match="prediction_error, surprisal"):
        methods.make_method("curiosity", 3, 1)


def test_fused_adam_matches_torch_adam_and_shares_its_checkpoint_layout():
    from intrinsic_reward.nets import mlp
    from intrinsic_reward.optim import FusedAdam
    torch.manual_seed(0)
    ours_net = mlp([4, 8, 2], "ReLU")
    torch_net = copy.deepcopy(ours_net)
    ours = FusedAdam(ours_net.parameters(), lr=1e-2)
    reference = torch.optim.Adam(torch_net.parameters(), lr=1e-2, fused=True)
    rng = torch.Generator().manual_seed(1)
    for _ in range(20):
        x, y = torch.randn(16, 4, generator=rng), torch.randn(16, 2, generator=rng)
        ours.step(torch.autograd.grad((ours_net(x) - y).pow(2).mean(), ours.params))
        reference.zero_grad()
        (torch_net(x) - y).pow(2).mean().backward()
        reference.step()
    for mine, theirs in zip(ours_net.parameters(), torch_net.parameters()):
        assert torch.equal(mine, theirs)
    loaded = FusedAdam(torch_net.parameters(), lr=1e-2)
    loaded.load_state_dict(reference.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(loaded.exp_avg_sqs, ours.exp_avg_sqs))
    assert float(loaded.steps[0]) == 20.0


@pytest.mark.parametrize("method_class, autograd_loss", [
    (PredictionError, lambda method, batch: torch.nn.functional.huber_loss(
        method.model.net(batch.inputs), batch.change, delta=1.0)),
    (Surprisal, lambda method, batch: -method.log_prob(batch).mean()),
])
def test_written_out_loss_gradients_equal_autograd(method_class, autograd_loss):
    """The model's training step uses the loss gradients written out in score_and_gradient;
    they equal autograd's through the same loss (errors beyond the clip included)."""
    method = method_class(3, 1, seed=0)
    rng = np.random.default_rng(4)
    obs, actions, next_obs = _linear_system_batch(rng, n=64)
    next_obs[:5] += 3.0                                        # clipped rows of eq. 4.2
    batch = methods.ModelBatch(obs, actions, next_obs)
    parameters = list(method.model.parameters())
    expected = torch.autograd.grad(autograd_loss(method, batch), parameters)
    predicted = method.model.net(batch.inputs)
    with torch.no_grad():
        _, output_gradient, log_std_gradient = method.score_and_gradient(predicted, batch)
    written = list(torch.autograd.grad(predicted, list(method.model.net.parameters()),
                                       output_gradient))
    if log_std_gradient is not None:                           # parameters() lists it first
        written.insert(0, log_std_gradient)
    for ours, theirs in zip(written, expected, strict=True):
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-7)


# --- one model per agent run (the IM node's table, intrinsic_reward.runs) -------------------

def _run_batch(run, rows=6, obs_size=4, seed=3):
    rng = np.random.default_rng(run)
    return {"run_id": run, "obs": rng.normal(size=(rows, obs_size)),
            "actions": rng.normal(size=(rows, 1)), "next_obs": rng.normal(size=(rows, obs_size)),
            "r_ex": rng.normal(size=rows), "seed": seed, "normalise": False}


def _rewards(rewarder, batch):
    return rewarder(batch["obs"], batch["actions"], batch["next_obs"], batch["r_ex"], 0.5)


def test_a_flood_of_foreign_runs_never_drops_a_live_runs_model():
    from intrinsic_reward.protocol import ProtocolError
    from intrinsic_reward.runs import RunModels
    now = [0.0]
    runs = RunModels("prediction_error", max_runs=4, idle_sec=600.0, clock=lambda: now[0])
    live = runs.model(_run_batch(1))
    reference = IntrinsicRewarder("prediction_error", 4, 1, seed=3)
    batch = _run_batch(1)
    np.testing.assert_array_equal(_rewards(live, batch)[0], _rewards(reference, batch)[0])
    refused = 0
    for foreign in range(100, 140):                 # 40 foreign run ids
        now[0] += 1.0
        try:
            runs.model(_run_batch(foreign))
        except ProtocolError as error:
            assert error.reason == "capacity" and "serves 4 runs" in str(error)
            refused += 1
    assert refused == 37                            # 3 fit beside the live run
    assert runs.model(_run_batch(1)) is live        # the same model, still learning
    np.testing.assert_array_equal(_rewards(live, batch)[0], _rewards(reference, batch)[0])
    # a run idle for IDLE_SEC makes room: the least recently used goes, not the live one
    now[0] += 600.0
    runs.model(_run_batch(1))
    runs.model(_run_batch(200))
    assert list(runs.models) == [101, 102, 1, 200]   # 100, the oldest, made room


def test_a_state_is_set_only_before_a_runs_first_batch_and_only_if_it_fits():
    import io
    from intrinsic_reward.protocol import ProtocolError
    from intrinsic_reward.runs import RunModels

    def payload(value):
        buffer = io.BytesIO()
        torch.save(value, buffer)
        return buffer.getvalue()

    runs = RunModels("prediction_error", max_runs=4)
    live = runs.model(_run_batch(1))
    _rewards(live, _run_batch(1))                  # it has learnt: its state is its own
    trained = runs.get(1)
    for run, data, why in (
            (1, trained, "has a model already"),            # a foreign set of a live run
            (2, payload(torch.zeros(3)), "a Tensor, not a model's state dict"),
            (3, b"\x00garbage", "unreadable state")):
        with pytest.raises(ProtocolError, match=why):
            runs.set(run, data)
    assert runs.models[1][1] is live and 2 not in runs.pending
    # a dict of another model's shapes: refused at the run's first batch, nothing kept
    other = IntrinsicRewarder("prediction_error", 2, 1, seed=3)
    _rewards(other, _run_batch(4, obs_size=2))
    runs.set(4, payload(other.state_dict()))
    with pytest.raises(ProtocolError, match="its saved state does not fit the model"):
        runs.model(_run_batch(4))
    assert 4 not in runs.models
    # a fitting state: the model of a resumed run starts from it (not from a fresh one)
    runs.set(5, trained)
    resumed, original = runs.model(_run_batch(5)), runs.model(_run_batch(1))
    batch = _run_batch(6)
    fresh = IntrinsicRewarder("prediction_error", 4, 1, seed=3)
    fresh_rewards = _rewards(fresh, batch)[0]
    resumed_rewards = _rewards(resumed, batch)[0]
    np.testing.assert_array_equal(resumed_rewards, _rewards(original, batch)[0])
    assert not np.array_equal(resumed_rewards, fresh_rewards)
    # states waiting for their runs' first batch are bounded, and none is dropped for another
    for run in (10, 11, 12, 13):
        runs.set(run, trained)
    with pytest.raises(ProtocolError, match="4 states wait for their runs' first batch"):
        runs.set(14, trained)
    assert set(runs.pending) == {10, 11, 12, 13}


def test_fused_adam_refuses_a_state_of_other_shapes():
    from intrinsic_reward.optim import FusedAdam
    parameter = torch.zeros(3, requires_grad=True)
    optimiser = FusedAdam([parameter], lr=0.1)
    optimiser.step([torch.ones(3)])
    state = optimiser.state_dict()
    state["state"][0]["exp_avg"] = torch.zeros(())        # broadcastable, but not its shape
    with pytest.raises(ValueError, match=r"exp_avg has shape \(\), its parameter's is \(3,\)"):
        FusedAdam([torch.zeros(3)], lr=0.1).load_state_dict(state)
