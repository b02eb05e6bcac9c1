"""Through the bridge, end to end (issue 12): ``rehearse`` (fake device, bridge, recorder,
driver in their own processes, over real TCP and DDS) with the classical controller and
with a trained TRPO policy, and ``train`` for 2 epochs on a bridge."""
import json
import re
import signal
from pathlib import Path

import pytest

from cartpole_sim import controller
from cartpole_sim.ros_common.launch import UsageError
from hw_bridge import rehearse
from rl_agent.recording.reader import BagReader

REHEARSE_TIMEOUT = 300.0      # a calibration, a 20 s episode, on 2 shared cores
STABILISATION_POLICY = Path(__file__).parent / "data" / "trpo-CartpoleStabShort-v0"
SWING_UP = "CartpoleSwingShort-v0"


def lockstep_return(task, seeds=(0, 1, 2)):
    """The classical controller's mean return on ``task`` in the in-process sim."""
    return sum(controller.run_episode(task, seed)["return"] for seed in seeds) / len(seeds)


def test_a_rehearsal_of_the_controller_swings_up_like_in_the_sim(ros_launch, tmp_path):
    swing = ros_launch("hw_bridge", "rehearse", params={"out": tmp_path}, label="rehearse")
    assert swing.wait(REHEARSE_TIMEOUT) == 0, swing.output()[-3000:]
    got = float(re.search(r"episode 1: return ([\d.]+)", swing.stdout()).group(1))
    expected = lockstep_return(SWING_UP)
    assert abs(got - expected) <= 0.05 * expected, (got, expected)
    safety = re.search(r"rehearse: safety: (.*)", swing.stdout()).group(1)
    for figure in ("faults 0", "estops 0", "resets 1", "failed_resets 0", "calibrated True"):
        assert figure in safety, safety
    bag = tmp_path / "rehearsal.mcap"
    assert f"rehearse: recorded {bag}" in swing.stdout()
    with BagReader(bag) as reader:
        counts = {name: topic.message_count for name, topic in reader.topics.items()}
    assert counts["/cartpole/joint_states"] > 10_000       # every device sample, 500 Hz
    assert counts["/cartpole/cmd_voltage"] >= 2000          # every answer of the episode
    assert counts["/diagnostics"] >= 10
    assert "Traceback" not in swing.output()


def test_a_trained_policy_holds_the_pole_and_train_runs_through_the_bridge(ros_launch,
                                                                           tmp_path):
    device = ros_launch("hw_bridge", "fake_device", "--port", "0", "--hold-upright",
                        label="device")
    port = device.wait_for_output(r"listening on 127\.0\.0\.1:(\d+)").group(1)
    bridge = ros_launch("hw_bridge", "bridge", remaps={"__ns": "/cartpole_0"},
                        params={"host": "127.0.0.1", "port": port}, label="bridge")
    bridge.wait_for_output(r"ready:")
    # the policy (1.000 of max in the sim) holds the pole the fake's person lets go of
    run = ros_launch("rl_agent", "run", label="run", params={
        "checkpoint": STABILISATION_POLICY, "plants": "[/cartpole_0]"})
    assert run.wait(REHEARSE_TIMEOUT) == 0, run.output()[-3000:]
    fraction = float(re.search(r"run: mean return [\d.]+ \(([\d.]+) of max\)",
                               run.stdout()).group(1))
    assert fraction >= 0.9, run.stdout()[-2000:]
    # and train learns on it: 3 epochs of 2 episodes, each reset by the bridge; the device
    # dies after the first epoch and comes back: the run loses that episode, not the run
    out = tmp_path / "run"
    train = ros_launch("rl_agent", "train", label="train", params={
        "algo": "ppo", "task": "CartpoleStabShort-v0", "epochs": 3, "seed": 1,
        "plants": "[/cartpole_0]", "out": out, "episodes_per_update": 2,
        "train_v_iters": 5, "timeout": 3.0})
    train.wait_for_output(r"epoch 1/3 ", timeout=REHEARSE_TIMEOUT)
    device.stop(signal.SIGKILL)
    bridge.wait_for_output(r"link fault")
    device = ros_launch("hw_bridge", "fake_device", "--port", port, "--hold-upright",
                        label="device_again")
    assert train.wait(REHEARSE_TIMEOUT) == 0, train.output()[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["epoch"] for row in rows] == [1, 2, 3] and "1 realtime plant(s)" in train.stdout()
    assert all(row["episodes"] == 2 and row["samples"] > 0 for row in rows)
    assert sum(row["lost_episodes"] for row in rows) <= 1, rows    # 0: died in a reset
    assert re.search(r"reconnected to 127\.0\.0\.1:\d+", bridge.output())
    assert "Traceback" not in run.output() + train.output() + bridge.output()


def test_rehearse_plans_its_processes_and_refuses_bad_parameters():
    task, isolate, processes = rehearse.plan({"checkpoint": str(STABILISATION_POLICY)}, 1234)
    assert (task, isolate) == ("CartpoleStabShort-v0", True)      # from the run's run.json
    assert list(processes) == ["device", "bridge", "record", "driver"]
    assert "--hold-upright" in processes["device"] and "--port" in processes["device"]
    assert "port:=1234" in processes["bridge"]
    task, _, processes = rehearse.plan({"record": "false"}, 1234)
    assert task == SWING_UP and "--hold-upright" not in processes["device"]
    assert "record" not in processes and "velocity_filter:=50.0" in processes["driver"]
    for values, message in (({"bogus": "1"}, "unknown parameter 'bogus'"),
                            ({"task": "Pendulum-v0"}, "invalid value 'Pendulum-v0'"),
                            ({"episodes": "0"}, "for parameter 'episodes'"),
                            ({"hold_upright": "maybe"}, "for parameter 'hold_upright'"),
                            ({"device_args": "'unclosed"}, "parameter 'device_args'"),
                            ({"checkpoint": "/nope"}, "no run directory or checkpoint")):
        with pytest.raises(UsageError, match=message):
            rehearse.plan(values, 1234)
