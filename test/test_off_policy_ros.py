"""DQN and DDPG over ROS (issue 4): each trains through ``ros2 run rl_agent train`` on two
sims in their own processes, matches the same run on in-process plants, resumes from its
run directory, and its checkpoint runs through ``ros2 run rl_agent run``."""
import json

import pytest

TIMEOUT = 120.0           # generous: 2 shared cores
# small enough that updates happen within two short stabilisation epochs
SMALL = {"replay_storage_size": 2000, "batch_size": 32, "steps_between_updates": 5,
         "steps_between_frozen_network_updates": 50}


def _metrics(out):
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("algo", ["dqn", "ddpg"])
def test_trains_over_ros_matches_local_resumes_and_runs(ros_launch, tmp_path, algo):
    sims = [ros_launch("cartpole_sim", "sim", remaps={"__ns": f"/cartpole_{i}"},
                       label=f"sim_{i}") for i in range(2)]
    for sim in sims:
        sim.wait_for_output(r"ready:")

    def train(out, transport, epochs, label):
        return ros_launch("rl_agent", "train", label=label, params={
            "algo": algo, "task": "CartpoleStabShort-v0", "epochs": epochs, "seed": 5,
            "plants": "[/cartpole_0, /cartpole_1]", "transport": transport,
            "out": str(out), **SMALL})

    ros_out, local_out = tmp_path / "ros", tmp_path / "local"
    ros, local = train(ros_out, "ros", 2, "train_ros"), train(local_out, "local", 3, "local")
    assert ros.wait(TIMEOUT) == 0, ros.output()
    assert f"train: {algo}" in ros.stdout() and "epoch 2/2" in ros.stdout()
    assert "samples/s" in ros.stdout()
    resumed = train(ros_out, "ros", 3, "train_resumed")       # a third epoch, resumed
    assert resumed.wait(TIMEOUT) == 0, resumed.output()
    assert f"resuming {ros_out} after epoch 2" in resumed.stdout()
    assert local.wait(TIMEOUT) == 0, local.output()

    ros_rows, local_rows = _metrics(ros_out), _metrics(local_out)
    assert [r["epoch"] for r in ros_rows] == [1, 2, 3]
    assert ros_rows[-1]["updates"] > 0
    assert ros_rows[-1]["total_samples"] == sum(r["samples"] for r in ros_rows)
    # Same seed, same episodes, same learning. (Only the first two epochs: a train node
    # started again reseeds the sims to seed + i, so the resumed ros epoch 3 starts from
    # other states than the local run's epoch 3.)
    for key in ("return_mean", "samples", "episode_length_mean", "updates", "buffer_size"):
        assert [r[key] for r in ros_rows[:2]] == [r[key] for r in local_rows[:2]], key

    run = ros_launch("rl_agent", "run", label="run", params={
        "checkpoint": str(ros_out), "episodes": 2, "plants": "[/cartpole_0]"})
    assert run.wait(TIMEOUT) == 0, run.output()
    assert f"run: {algo} after epoch 3" in run.stdout()
    assert run.stdout().count("episode ") == 2 and "mean return" in run.stdout()
