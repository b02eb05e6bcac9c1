"""Trainer's stop_at: evaluations from evaluate_from on, the stop, and a solved run's resume."""
import numpy as np
import torch

from cartpole_sim.tasks import VecTaskEnv
from rl_agent import trainer as trainer_module
from rl_agent.run_dir import RunDir
from rl_agent.trainer import EpochResult, Trainer

TASK = "CartpoleStabShort-v0"


class ScriptedAgent:
    """Training returns from a script, one fraction of the maximum per epoch."""

    intrinsic = None

    def __init__(self, fractions, maximum):
        self.fractions, self.maximum, self.epochs = fractions, maximum, 0

    def run_epoch(self, env):
        value = self.fractions[self.epochs] * self.maximum
        self.epochs += 1
        return EpochResult(np.full(2, value), np.zeros(2), np.full(2, 10), 20, 0.01, 0.01)

    def act_deterministic(self, obs):
        return np.zeros((len(obs), 1))

    def state_dict(self):
        return {"epochs": torch.tensor(self.epochs)}

    def load_state_dict(self, state):
        self.epochs = int(state["epochs"])


def test_stops_at_the_first_passing_evaluation_and_a_resume_stops_at_once(tmp_path,
                                                                          monkeypatch):
    env = VecTaskEnv(TASK, 2, seed=0)
    maximum = env.spec.max_return
    evaluated = []
    results = {3: 0.7, 4: 0.995}          # epoch → the deterministic policy's fraction

    def fake_evaluate(agent, env, episodes):
        evaluated.append((agent.epochs, episodes))
        env.reset()                       # evaluation episodes draw start states too
        return np.full(episodes, results[agent.epochs] * maximum)
    monkeypatch.setattr(trainer_module, "evaluate", fake_evaluate)
    lines = []
    agent = ScriptedAgent([0.1, 0.4, 0.6, 0.8, 0.9, 0.95, 0.99], maximum)
    run = Trainer(agent, env, RunDir(str(tmp_path)), 7, progress=lines.append, stop_at=0.99,
                  evaluate_from=0.5, evaluation_episodes=3)
    rows = run.run()
    assert evaluated == [(3, 3), (4, 3)]      # from the first epoch at ≥ 0.5, until solved
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]
    assert run.solved["epoch"] == 4 and abs(run.solved["fraction"] - 0.995) < 1e-9
    # the epoch is committed after its evaluation: a resume continues from the same starts
    saved = RunDir(str(tmp_path)).load_checkpoint()["env_random_state"]
    assert repr(saved) == repr(env.random_state())
    assert sum(line.startswith("evaluation after epoch 3: 3 deterministic episodes")
               for line in lines) == 1
    again = Trainer(ScriptedAgent([0.99] * 7, maximum), env, RunDir(str(tmp_path)), 7,
                    progress=lines.append, stop_at=0.99)
    assert again.run() == [] and again.solved["epoch"] == 4
    assert lines[-1].startswith("solved at epoch 4 already (evaluated 0.995 of max")
    higher = Trainer(ScriptedAgent([0.1] * 7, maximum), env, RunDir(str(tmp_path)), 7,
                     progress=lines.append, stop_at=0.999, evaluate_from=0.9)
    assert [r["epoch"] for r in higher.run()] == [5, 6, 7]   # a higher goal trains on


def test_without_stop_at_nothing_is_evaluated(tmp_path, monkeypatch):
    env = VecTaskEnv(TASK, 1, seed=0)
    monkeypatch.setattr(trainer_module, "evaluate", lambda *a: 1 / 0)
    rows = Trainer(ScriptedAgent([1.0] * 3, env.spec.max_return), env, RunDir(str(tmp_path)),
                   3, progress=lambda line: None).run()
    assert len(rows) == 3
