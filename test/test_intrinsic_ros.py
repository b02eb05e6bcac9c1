"""The IM node over DDS (issue 5): answers, refuses malformed batches with an error, gives
the same rewards as in-process, every algorithm trains with each method over ROS, and a
dead IM node is a clear timeout error."""
import json
import signal

import numpy as np
import pytest
import torch
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from intrinsic_reward import protocol
from intrinsic_reward.methods import METHODS, IntrinsicRewarder
from rl_agent.algorithms.registry import ALGORITHM_CLASSES

TRAIN_TIMEOUT = 240.0
RUN = 12345                 # a run id
FAST = {"epochs": 1, "task": "CartpoleStabShort-v0"}
FAST_BY_ALGO = {"trpo": {"train_v_iters": 2, "episodes_per_update": 2},
                "ppo": {"train_v_iters": 2, "episodes_per_update": 2},
                "dqn": {"batch_size": 16}, "ddpg": {"batch_size": 16}}


def _metrics(out):
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _im_node(ros_launch, method):
    node = ros_launch("intrinsic_reward", "node", params={"method": method},
                      label=f"im_{method}")
    node.wait_for_output(r"ready:")
    return node


def _client(ros_node):
    client = ros_node("im_test_client", namespace="/train")
    answers = []
    publisher = client.node.create_publisher(Float64MultiArray, "/train/transitions", 10)
    client.node.create_subscription(Float64MultiArray, "/train/rewards",
                                    lambda msg: answers.append(msg), 10)
    client.wait_for_subscribers(publisher)
    client.wait_for_publishers("/train/rewards")
    return client, publisher, answers


def _batch(rng, n=50):
    obs, next_obs = rng.normal(size=(n, 5)), rng.normal(size=(n, 5))
    return obs, rng.uniform(-5, 5, (n, 1)), next_obs, rng.uniform(0, 2, n)


def test_node_answers_like_in_process_and_refuses_malformed_batches(ros_launch, ros_node):
    node = _im_node(ros_launch, "prediction_error")
    client, publisher, answers = _client(ros_node)
    rng = np.random.default_rng(0)
    local = IntrinsicRewarder("prediction_error", 5, 1, seed=4)
    for batch_id in range(3):
        if batch_id == 2:        # another run's first batch never touches this run's model
            publisher.publish(protocol.pack_transitions(0, RUN + 1, "prediction_error",
                                                        *_batch(rng), 0.3, 4, False))
            client.spin_until(lambda: len(answers) == 3, message="the other run's rewards")
            answers.pop()
        obs, actions, next_obs, r_ex = _batch(rng)
        publisher.publish(protocol.pack_transitions(batch_id, RUN, "prediction_error", obs,
                                                    actions, next_obs, r_ex, 0.3, 4, False))
        client.spin_until(lambda: len(answers) == batch_id + 1, message="rewards")
        assert protocol.rewards_ids(answers[-1]) == (batch_id, RUN)
        got_ex, got_im, got_aug = protocol.unpack_rewards(answers[-1], len(r_ex))
        r_im, r_aug = local(obs, actions, next_obs, r_ex, 0.3)
        np.testing.assert_array_equal(got_ex, r_ex)
        np.testing.assert_array_equal(got_im, r_im)
        np.testing.assert_array_equal(got_aug, r_aug)

    bad = protocol.pack_transitions(7, RUN, "prediction_error", *_batch(rng), 0.3, 4, False)
    wrong_width = Float64MultiArray(data=list(bad.data)[:-1])
    with_nan = Float64MultiArray(data=list(bad.data))
    with_nan.data[20] = float("nan")
    other_method = protocol.pack_transitions(8, RUN, "surprisal", *_batch(rng), 0.3, 4, False)
    for message, why in ((wrong_width, "do not make rows of width 12"),
                         (with_nan, "NaN"), (other_method, "computes prediction_error")):
        count = len(answers)
        publisher.publish(message)
        client.spin_until(lambda: len(answers) > count, message="error answer")
        try:
            protocol.unpack_rewards(answers[-1], 50)
            raise AssertionError("a malformed batch was answered with rewards")
        except protocol.ProtocolError as error:
            assert why in str(error)
    assert node.alive
    node.wait_for_output(r"refused 3 message\(s\) on /train/transitions so far \(rows 1, "
                         r"non-finite 1, method 1\)")


def _train(ros_launch, out, label, algo, **params):
    return ros_launch("rl_agent", "train", label=label, params={
        "plants": "[/cartpole_0, /cartpole_1]", "seed": 2, "out": str(out), "algo": algo,
        **FAST, **FAST_BY_ALGO.get(algo, {}), **params})


def test_every_algorithm_trains_with_each_method_over_ros(ros_launch, tmp_path):
    for i in range(2):
        ros_launch("cartpole_sim", "sim", remaps={"__ns": f"/cartpole_{i}"},
                   label=f"sim_{i}").wait_for_output(r"ready:")
    for method in METHODS:
        node = _im_node(ros_launch, method)
        for algo in ALGORITHM_CLASSES:
            out = tmp_path / f"{algo}-{method}"
            train = _train(ros_launch, out, f"{algo}_{method}", algo=algo, intrinsic=method)
            assert train.wait(TRAIN_TIMEOUT) == 0, train.output()
            row = _metrics(out)[-1]
            assert row["intrinsic_time"] > 0 and np.isfinite(row["r_im_mean"])
        node.stop()
    # the ROS rewards are the in-process ones: same returns, same mean R_im (for DQN with
    # each update's batch asked for one update ahead, docs/off_policy.md)
    for algo in ("ppo", "dqn"):
        local = _train(ros_launch, tmp_path / f"{algo}-local", f"{algo}_local", algo=algo,
                       intrinsic="surprisal", intrinsic_transport="local")
        assert local.wait(TRAIN_TIMEOUT) == 0, local.output()
        ros_row = _metrics(tmp_path / f"{algo}-surprisal")[-1]
        local_row = _metrics(tmp_path / f"{algo}-local")[-1]
        for key in ("return_mean", "r_im_mean", "samples"):
            assert ros_row[key] == local_row[key], (algo, key)


def test_a_dead_im_node_gives_a_timeout_error(ros_launch, tmp_path):
    train = _train(ros_launch, tmp_path / "r", "train", algo="ppo", transport="local",
                   intrinsic="prediction_error", timeout=3.0)
    assert train.wait(TRAIN_TIMEOUT) == 1
    error = train.stderr().strip().splitlines()[-1]
    assert error.startswith("train: error: intrinsic reward node") and "3 s" in error
    assert "Traceback" not in train.output()


@pytest.mark.parametrize("bad, shown", [(1e308, "1e+308"), (float("nan"), "nan")])
def test_a_non_finite_answer_stops_the_run_and_keeps_the_good_checkpoint(
        ros_launch, ros_node, tmp_path, bad, shown):
    """A fake IM node answers epoch 1 well and then NaN or 1e308: the run stops with one
    line naming the node and the batch; the checkpoint stays at epoch 1."""
    fake = ros_node("fake_im", namespace="/train")
    publisher = fake.node.create_publisher(Float64MultiArray, "/train/rewards", 10)

    def answer(msg):
        batch = protocol.unpack_transitions(msg)
        r_ex = batch["r_ex"]
        r_im = np.full(len(r_ex), 0.01 if batch["batch_id"] == 0 else bad)
        publisher.publish(protocol.pack_rewards(batch["batch_id"], batch["run_id"], r_ex, r_im,
                                                r_ex + r_im))

    fake.node.create_subscription(Float64MultiArray, "/train/transitions", answer, 10)
    states = fake.node.create_publisher(UInt8MultiArray, "/train/intrinsic_state_reply", 10)

    def state(msg):                               # a model it does not keep: empty states
        _, run, request, _ = protocol.unpack_state_request(msg)
        states.publish(protocol.pack_state_reply(run, request))

    fake.node.create_subscription(UInt8MultiArray, "/train/intrinsic_state", state, 10)
    out = tmp_path / "r"
    train = _train(ros_launch, out, "train", algo="ppo", transport="local",
                   intrinsic="prediction_error", epochs=3)
    fake.spin_until(lambda: train.returncode is not None, timeout=TRAIN_TIMEOUT,
                    message="train to end")
    assert train.returncode == 1, train.output()
    error = train.stderr().strip()
    assert error == (f"train: error: epoch 2: intrinsic reward node, batch 1: r_im holds {shown} "
                     "(entry 0); numbers must be finite and within ±1e+09; the checkpoint of "
                     "epoch 1 stays"), error
    assert [row["epoch"] for row in _metrics(out)] == [1]
    assert torch.load(out / "checkpoint.pt", weights_only=True)["epoch"] == 1


@pytest.mark.parametrize("algo, keys", [
    ("ppo", ("return_mean", "samples", "r_im_mean", "value_loss", "kl")),
    ("dqn", ("return_mean", "samples", "r_im_mean", "loss", "q_mean"))])
def test_a_resumed_run_gets_its_model_back_from_the_im_node(ros_launch, tmp_path, algo, keys):
    """In-process plants, the IM node over ROS: a train SIGKILLed in epoch 3 and resumed
    by a new train process, against a new IM node (as the system starts one), gives
    exactly the numbers of 4 epochs in one go (the model's state travels with the
    checkpoint; DQN's epochs leave no batch pending)."""
    def train(out, label):
        return _train(ros_launch, tmp_path / out, label, algo=algo, transport="local",
                      intrinsic="surprisal", epochs=4)

    node = _im_node(ros_launch, "surprisal")
    whole = train("whole", "whole")
    assert whole.wait(TRAIN_TIMEOUT) == 0, whole.output()
    node.stop()
    node = _im_node(ros_launch, "surprisal")
    cut = train("cut", "cut")
    cut.wait_for_output(r"epoch 2/4", timeout=TRAIN_TIMEOUT)
    cut.stop(signal.SIGKILL)
    assert cut.returncode == -signal.SIGKILL
    state = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    assert state["epoch"] in (2, 3)                            # killed in epoch 3
    assert state["agent"]["intrinsic"]["method"]["model"]      # the node's model, saved
    node.stop()
    node = _im_node(ros_launch, "surprisal")                   # it knows nothing of the run
    resumed = train("cut", "resumed")
    assert resumed.wait(TRAIN_TIMEOUT) == 0, resumed.output()
    assert [[r[k] for k in keys] for r in _metrics(tmp_path / "cut")] == \
        [[r[k] for k in keys] for r in _metrics(tmp_path / "whole")]
    assert node.alive
