"""Realtime driving (issue 12, item 5): the agent answers every hold_steps-th state of a
plant that ticks on its own (the sim in mode:=realtime), scores exactly the states the
plant produced, counts late answers as deadline misses, and train, run and controller
all work on such a plant (docs/realtime.md)."""
import json
import re
import time

import numpy as np
import pytest

TIMEOUT = 120.0        # generous: 2 shared cores
SLOW_STEPS = 10
SLOW_ANSWER_SEC = 0.03      # three periods of 10 ms


class _CountingPlants:
    """A realtime plant's counters (a PlantTiming), moved by :class:`_Agent`."""

    deadline_misses = 0
    state_gaps = 0
    lost_episodes = 0


class _Agent:
    """An Agent whose epoch n only adds n - 1 deadline misses (and 2 gaps in epoch 3)."""

    intrinsic = None

    def __init__(self, timing):
        self.timing, self.epochs = timing, 0

    def run_epoch(self, env):
        from rl_agent.trainer import EpochResult
        self.epochs += 1
        self.timing.deadline_misses += self.epochs - 1
        self.timing.state_gaps += 2 if self.epochs == 3 else 0
        one = np.ones(1)
        return EpochResult(one, one, one, 1, 0.1, 0.1)

    def act_deterministic(self, obs):
        return np.zeros((len(obs), 1))

    def state_dict(self):
        return {"epochs": self.epochs}

    def load_state_dict(self, state):
        self.epochs = state["epochs"]


def test_each_epoch_reports_the_misses_and_gaps_of_its_own_steps(tmp_path):
    from cartpole_sim.tasks import VecTaskEnv
    from rl_agent.run_dir import RunDir
    from rl_agent.trainer import Agent, PlantTiming, Trainer
    timing, lines = _CountingPlants(), []
    agent = _Agent(timing)
    assert isinstance(timing, PlantTiming) and isinstance(agent, Agent)
    rows = Trainer(agent, VecTaskEnv("CartpoleStabShort-v0"), RunDir(str(tmp_path)), 3,
                   progress=lines.append, timing=timing).run()
    assert [(r["deadline_misses"], r["state_gaps"]) for r in rows] == [(0, 0), (1, 0), (2, 2)]
    assert "deadline" not in lines[0] and lines[1].endswith("  deadline misses 1")
    assert lines[2].endswith("  deadline misses 2  state gaps 2")
    (tmp_path / "local").mkdir()
    local = Trainer(_Agent(_CountingPlants()), VecTaskEnv("CartpoleStabShort-v0"),
                    RunDir(str(tmp_path / "local")), 1, progress=lines.append).run()
    assert local[0]["deadline_misses"] == local[0]["state_gaps"] == 0


def _sim(ros_launch, namespace, mode="realtime"):
    return ros_launch("cartpole_sim", "sim", params={"mode": mode},
                      remaps={"__ns": namespace}, label=f"sim{namespace.replace('/', '_')}")


def _recorder(ros_node, topic):
    """(tick -> state) of every JointState on ``topic``, recorded by a node of its own."""
    from sensor_msgs.msg import JointState

    from cartpole_sim import contract
    recorder, codec, seen = ros_node("recorder"), contract.JointStateCdr(), {}

    def record(data):
        tick, state, _ = codec.unpack(data)
        seen[tick] = state

    recorder.node.create_subscription(JointState, topic, record, contract.STATE_QOS, raw=True)
    return recorder, seen


def test_the_agent_scores_each_produced_state_once_and_counts_slow_answers(ros_launch, ros_node):
    from cartpole_sim.plant_client import RemotePlants, make_task_env
    from cartpole_sim.ros_common.process import JobError
    from rl_agent.trainer import PlantTiming
    sims = [_sim(ros_launch, "/rt_0"), _sim(ros_launch, "/lk_0", mode="lockstep")]
    for sim in sims:
        sim.wait_for_output(r"ready:")
    agent = ros_node("agent")
    mixed = RemotePlants(agent.node, agent.executor, ["/lk_0", "/rt_0"], timeout=TIMEOUT)
    try:
        with pytest.raises(JobError) as refused:
            mixed.connect()
    finally:
        mixed.destroy()
    assert str(refused.value) == ("plants of both modes in one run (/lk_0 lockstep, /rt_0 "
                                  "realtime); drive lockstep and realtime plants in separate "
                                  "runs")

    recorder, produced = _recorder(ros_node, "/rt_0/joint_states")
    recorder.spin_until(lambda: produced, message="the realtime sim's stream")
    env = make_task_env("CartpoleSwingShort-v0", ["/rt_0"], "ros", 5, agent.node,
                        agent.executor, timeout=TIMEOUT)
    plants = env.plant
    assert plants.mode == "realtime" and isinstance(plants, PlantTiming)
    env.reset()
    scored = [plants.state[0].copy()]          # the episode's first state (a random draw)
    voltages = np.tile([1.0, -1.0], 25)
    misses = []
    for step, voltage in enumerate(voltages):
        if 20 <= step < 20 + SLOW_STEPS:
            time.sleep(SLOW_ANSWER_SEC)        # a slow policy: the answer comes too late
        before = plants.deadline_misses
        trajectory = plants.advance(np.array([voltage]), 5)
        misses.append(plants.deadline_misses - before)
        scored += list(trajectory[1:, 0])
    first_tick = recorder.spin_until(lambda: next(
        (k for k, state in produced.items() if np.array_equal(state, scored[0])), None),
        message="the episode's first state")
    recorder.spin_until(lambda: max(produced) >= first_tick + len(scored),
                        message="the recorder to catch up")
    # exactly the states the plant published, in plant order, none skipped or invented
    expected = [produced[first_tick + k] for k in range(len(scored))]
    assert np.array_equal(np.array(scored), np.array(expected))
    assert plants.state_gaps == 0 and plants.answers == len(voltages)
    slow = sum(misses[20:20 + SLOW_STEPS])
    assert slow >= SLOW_STEPS // 2, misses     # each slow answer is three periods late
    assert plants.deadline_misses == sum(misses)
    print(f"deadline misses per step: {misses}")
    plants.destroy()


def test_controller_balances_a_realtime_sim(ros_launch):
    _sim(ros_launch, "/cartpole").wait_for_output(r"ready:")
    controller = ros_launch("cartpole_sim", "controller", params={
        "task": "CartpoleStabShort-v0", "progress_period": 1.0, "timeout": 30.0})
    controller.wait_for_output(r"controller: CartpoleStabShort-v0 on /cartpole \(realtime\)",
                               timeout=TIMEOUT)
    line = controller.wait_for_output(
        r"t +3\.0 s .* pole +([0-9.]+) deg from upright +(\w+) +return (\d+)", timeout=TIMEOUT)
    degrees, mode, episode_return = float(line[1]), line[2], int(line[3])
    assert degrees < 10.0 and mode == "balancing"
    assert episode_return >= 0.95 * 2.0 * 1500        # 1500 ticks of 3 s, ~2 per tick
    assert controller.stop() == 130 and "Traceback" not in controller.output()


def test_train_then_run_on_a_realtime_sim_report_deadline_misses(ros_launch, tmp_path):
    _sim(ros_launch, "/cartpole_0").wait_for_output(r"ready:")
    out = tmp_path / "run"
    train = ros_launch("rl_agent", "train", label="train", params={
        "algo": "ppo", "task": "CartpoleStabShort-v0", "epochs": 2, "seed": 3,
        "plants": "[/cartpole_0]", "out": str(out), "episodes_per_update": 2,
        "train_v_iters": 2})
    assert train.wait(TIMEOUT) == 0, train.output()
    assert "1 realtime plant(s) over ros" in train.stdout()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    for row in rows:
        assert row["deadline_misses"] >= 0 and row["state_gaps"] == 0
        assert row["samples"] > 0 and row["return_mean"] > 0
    for row, line in zip(rows, re.findall(r"epoch \d/2 .*", train.stdout())):
        assert ("deadline misses" in line) == (row["deadline_misses"] > 0), line

    run = ros_launch("rl_agent", "run", label="run", params={
        "checkpoint": str(out), "episodes": 2, "plants": "[/cartpole_0]"})
    assert run.wait(TIMEOUT) == 0, run.output()
    assert run.stdout().count("episode ") == 2
    summary = re.search(r"run: (\d+) deadline misses in (\d+) answers, 0 state gaps",
                        run.stdout())
    assert summary and 0 <= int(summary[1]) <= int(summary[2]) and int(summary[2]) > 0, \
        run.stdout()
