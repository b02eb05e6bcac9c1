"""Integrity of a run (issue 11): one writer per run directory, metrics that never lose or
duplicate a row whatever moment a kill comes at, no non-finite number in a checkpoint."""
import json
import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from cartpole_sim import tasks
from rl_agent import config as configs
from rl_agent.algorithms.registry import ALGORITHM_CLASSES
from rl_agent.finite import NonFiniteError
from rl_agent.intrinsic import LocalIntrinsic
from rl_agent.metrics import EPOCH_FIELDS
from rl_agent.run_dir import RunDir, RunDirError
from rl_agent.trainer import Trainer

DETERMINISTIC = ("epoch", "episodes", "return_mean", "return_min", "return_max",
                 "shadow_return_mean", "episode_length_mean", "samples", "total_samples")


def _row(epoch):
    return {**dict.fromkeys(EPOCH_FIELDS, 0.0), "epoch": epoch, "return_mean": 10.0 * epoch}


def test_one_writer_the_holder_named_and_a_dead_holder_no_lock(tmp_path):
    first, second = RunDir(str(tmp_path / "run")), RunDir(str(tmp_path / "run"))
    first.lock("train ppo seed 3")
    with pytest.raises(RunDirError, match=rf"in use by pid {os.getpid()} on .*\(train ppo "
                                          r"seed 3, since "):
        second.lock("train ppo seed 3")
    assert "train ppo seed 3" in second.holder()
    with pytest.raises(RunDirError, match="in use by pid"):
        second.check({"algo": "ppo"})
    first.unlock()
    assert second.holder() is None
    code = ("import os, signal\nfrom rl_agent.run_dir import RunDir\n"
            f"RunDir({str(tmp_path / 'dead')!r}).lock('doomed')\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == -9
    dead = RunDir(str(tmp_path / "dead"))
    assert "doomed" in open(dead.lock_file, encoding="utf-8").read()   # the file stays …
    assert dead.holder() is None                                       # … but holds nothing
    dead.lock("next")


def test_a_damaged_line_is_kept_aside_and_later_rows_survive(tmp_path):
    run = RunDir(str(tmp_path / "run"))
    os.makedirs(run.path)
    with open(run.metrics_file, "w", encoding="utf-8") as handle:
        handle.write(json.dumps(_row(1)) + "\n" + '{"epoch": 2, "retu\x00\n'
                     + json.dumps(_row(3)) + "\n" + json.dumps(_row(4)) + "\n" + '{"epo')
    assert [r["epoch"] for r in run.read_metrics()] == [1, 3, 4]
    assert run.repair_metrics(3) == (2, [2])
    assert [r["epoch"] for r in run.read_metrics()] == [1, 3]
    assert open(run.damaged_file, encoding="utf-8").read().splitlines() == [
        '{"epoch": 2, "retu\x00', '{"epo']
    assert run.damaged_lines() == []


def test_a_damaged_line_is_restored_from_the_checkpoint(tmp_path):
    # the trainer's checkpoint holds every row: a run whose line 2 was damaged resumes
    # with all its rows, and is whole for report and experiment again
    path = str(tmp_path / "run")
    whole = _trainer(path, 3).run()
    run = RunDir(path)
    lines = open(run.metrics_file, encoding="utf-8").read().splitlines()
    lines[1] = lines[1][:30] + "\x00" + lines[1][31:]
    open(run.metrics_file, "w", encoding="utf-8").write("\n".join(lines) + "\n")
    assert run.metrics_problem() is not None
    said = []
    trainer = _trainer(path, 4)
    trainer.progress = said.append
    trainer.run()
    assert [r["epoch"] for r in run.read_metrics()] == [1, 2, 3, 4]
    assert run.read_metrics()[:3] == whole and run.metrics_problem() is None
    assert any("1 damaged line(s) kept aside" in line for line in said), said
    assert not any("no row for epoch" in line for line in said), said


def test_a_row_without_its_checkpoint_is_dropped_and_a_missing_last_row_restored(tmp_path):
    run = RunDir(str(tmp_path / "run"))
    os.makedirs(run.path)
    run.append_metrics(_row(1))                 # killed before the first checkpoint
    assert run.repair_metrics(0) == (0, [])
    assert run.read_metrics() == []
    run.append_metrics(_row(1))
    assert run.repair_metrics(2, [_row(1), _row(2)]) == (0, [])  # killed before appending 2
    assert [r["epoch"] for r in run.read_metrics()] == [1, 2]


def _trainer(path, epochs, fail=None):
    config = configs.override(configs.load("trpoSwingup"),
                              {"episodes_per_update": 2, "train_v_iters": 3})
    env = tasks.VecTaskEnv("CartpoleStabShort-v0", 2, seed=1)
    agent = ALGORITHM_CLASSES["trpo"](config, env.spec.observation_size, 1, seed=1)
    run = RunDir(path)
    run.describe({"algo": "trpo"})
    if fail is not None:
        fail(run, env)
    return Trainer(agent, env, run, epochs, progress=lambda line: None)


def _sigkill():
    os.kill(os.getpid(), signal.SIGKILL)


def kill_at(phase, epoch=2):
    """A patch of the run directory and env that SIGKILLs this process at ``phase`` of
    epoch ``epoch``: no exception, no cleanup, what a kill or a power loss does."""
    def patch(run, env):
        save, append, step = run.save_checkpoint, run.append_metrics, env.step
        steps_in_epoch = []

        def save_checkpoint(state):
            if state["epoch"] == epoch and phase == "before checkpoint":
                _sigkill()
            if state["epoch"] == epoch and phase == "checkpoint half written":
                with open(run.checkpoint_file + ".tmp", "wb") as handle:
                    handle.write(b"PK\x03\x04 torn")
                _sigkill()
            save(state)
            if state["epoch"] == epoch and phase == "after checkpoint":
                _sigkill()

        def append_metrics(row):
            if row["epoch"] == epoch and phase == "row half written":
                with open(run.metrics_file, "a", encoding="utf-8") as handle:
                    handle.write(json.dumps(row)[:25])
                _sigkill()
            append(row)
            if row["epoch"] == epoch and phase == "after row":
                _sigkill()
            if row["epoch"] == epoch - 1:
                steps_in_epoch.append(0)          # epoch ``epoch`` is sampling from here

        def env_step(*args, **kwargs):
            if steps_in_epoch and phase == "mid-epoch":
                steps_in_epoch[0] += 1
                if steps_in_epoch[0] == 10:
                    _sigkill()
            return step(*args, **kwargs)

        run.save_checkpoint, run.append_metrics, env.step = \
            save_checkpoint, append_metrics, env_step
    return patch


@pytest.mark.parametrize("phase", ["mid-epoch", "before checkpoint", "checkpoint half written",
                                   "after checkpoint", "row half written", "after row"])
def test_a_kill_at_any_moment_of_an_epoch_loses_and_repeats_nothing(tmp_path, phase):
    whole = _trainer(str(tmp_path / "whole"), 3).run()
    cut = str(tmp_path / "cut")
    code = ("import sys\nimport torch\n"
            f"torch.set_num_threads({torch.get_num_threads()})\n"   # this process's numbers
            f"sys.path.insert(0, {os.path.dirname(__file__)!r})\n"
            "from test_run_dir import _trainer, kill_at\n"
            f"_trainer({cut!r}, 3, kill_at({phase!r})).run()\n")
    killed = subprocess.run([sys.executable, "-c", code], timeout=300, capture_output=True,
                            text=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert 1 <= len(RunDir(cut).read_metrics()) <= 2        # it died in epoch 2
    _trainer(cut, 3).run()
    resumed = RunDir(cut).read_metrics()
    assert [[r[k] for k in DETERMINISTIC] for r in resumed] == \
        [[r[k] for k in DETERMINISTIC] for r in whole]


def test_usable_numbers():
    from rl_agent.finite import require_finite, require_finite_state
    require_finite("r", [0.0, -1e9, 1e9, 3.5])
    for bad, shown in ((float("nan"), "nan"), (float("inf"), "inf"), (1e308, "1e+308"),
                       (-2e9, "-2000000000.0")):
        with pytest.raises(NonFiniteError, match=rf"^r holds {re.escape(shown)} \(entry 1\)"):
            require_finite("r", [1.0, bad, 2.0])
    state = {"policy": {"w": torch.zeros(3)}, "buffer": [torch.ones(2), {"x": 1.5}]}
    require_finite_state("s", state)
    state["buffer"][0][1] = float("nan")
    with pytest.raises(NonFiniteError, match=r"^s: buffer\[0\] holds non-finite values$"):
        require_finite_state("s", state)


class _Poison:
    """The intrinsic model's rewards from its ``at``-th batch on replaced by ``value``."""

    def __init__(self, rewarder, at, value):
        self.rewarder, self.at, self.value, self.calls = rewarder, at, value, 0

    def __call__(self, obs, actions, next_obs, r_ex, scale):
        self.calls += 1
        r_im, r_aug = self.rewarder(obs, actions, next_obs, r_ex, scale)
        if self.calls >= self.at:
            r_im = np.full_like(r_im, self.value)
        return r_im, r_aug

    def state_dict(self):
        return self.rewarder.state_dict()


@pytest.mark.parametrize("value", [float("nan"), 1e308])
def test_a_non_finite_reward_stops_the_run_and_the_good_checkpoint_stays(tmp_path, value):
    trainer = _trainer(str(tmp_path / "run"), 4)
    source = LocalIntrinsic("prediction_error", 5, 1, seed=0)
    source.rewarder = _Poison(source.rewarder, 3, value)
    trainer.agent.intrinsic = source
    with pytest.raises(NonFiniteError, match=r"^epoch 3: intrinsic model \(prediction_error\): "
                                             r"r_im holds .*; the checkpoint of epoch 2 stays$"):
        trainer.run()
    assert trainer.run_dir.load_checkpoint()["epoch"] == 2
    assert [r["epoch"] for r in trainer.run_dir.read_metrics()] == [1, 2]


@pytest.mark.parametrize("algo, overrides, network, message", [
    ("dqn", {"batch_size": 16}, lambda agent: agent.q[0].weight, r"update \d+: loss = nan"),
    ("trpo", {"episodes_per_update": 2, "train_v_iters": 3},
     lambda agent: agent.value.net.net[0].weight, r"advantages holds nan")])
def test_a_non_finite_loss_stops_the_run_naming_its_update(tmp_path, algo, overrides, network,
                                                           message):
    # a network turned NaN in the middle of epoch 2's sampling: the family's own check
    # (every update's loss and statistics; the advantages) stops the run before the end
    # of the epoch, and the checkpoint of epoch 1 stays
    config = configs.override(configs.load({"dqn": "dqnswingupRARE",
                                            "trpo": "trpoSwingup"}[algo]), overrides)
    env = tasks.VecTaskEnv("CartpoleStabShort-v0", 2, seed=1)
    agent = ALGORITHM_CLASSES[algo](config, env.spec.observation_size, 1, seed=1)
    run = RunDir(str(tmp_path / "run"))
    run.describe({"algo": algo})
    trainer = Trainer(agent, env, run, 3, progress=lambda line: None)
    step, steps = env.step, []

    def poisoned_step(*args, **kwargs):
        if trainer.epoch == 1:
            steps.append(1)
            if len(steps) == 3:
                with torch.no_grad():
                    network(agent).fill_(float("nan"))
        return step(*args, **kwargs)

    env.step = poisoned_step
    with pytest.raises(NonFiniteError, match=rf"^epoch 2: {message}.*; the checkpoint of "
                                             r"epoch 1 stays$"):
        trainer.run()
    assert run.load_checkpoint()["epoch"] == 1
    assert [r["epoch"] for r in run.read_metrics()] == [1]


def test_a_non_finite_parameter_never_reaches_the_checkpoint(tmp_path):
    trainer = _trainer(str(tmp_path / "run"), 3)
    run_epoch = trainer.agent.run_epoch

    def poisoned(env):
        result = run_epoch(env)
        if trainer.epoch == 1:              # during epoch 2
            with torch.no_grad():
                trainer.agent.policy.log_std.fill_(float("inf"))
        return result

    trainer.agent.run_epoch = poisoned
    with pytest.raises(NonFiniteError, match=r"^epoch 2: the agent's state: policy\.log_std "
                                             r"holds non-finite values; the checkpoint of "
                                             r"epoch 1 stays$"):
        trainer.run()
    assert trainer.run_dir.load_checkpoint()["epoch"] == 1
