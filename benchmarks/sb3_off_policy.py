"""Our DQN and DDPG against Stable-Baselines3's, side by side in one run: DQN on
CartpoleStabShort-v0, DDPG on Pendulum-v0 (the tasks and hyperparameters of
test/test_learning.py), same sample budget, same seeds, one env each; then
every final policy is evaluated deterministically on the same episodes.

- Ours: :class:`rl_agent.algorithms.dqn.DQN` / :class:`rl_agent.algorithms.ddpg.DDPG` on our
  :class:`cartpole_sim.tasks.VecTaskEnv` (one plant, seed s), epochs of one episode until
  the budget is reached (the last epoch may overshoot it).
- SB3: ``stable_baselines3.DQN`` / ``DDPG`` on ``gymnasium.make(task)`` (our Gymnasium
  adapter, seeded s through ``make_vec_env``); for DQN wrapped in :class:`DiscreteVoltages`
  (Discrete(5) → the config's voltages). ``learn(total_timesteps=budget)``.
- Evaluation: ``common.evaluate_policy`` (the adapter, episodes seeded 10000, 10001, …).
- Ratios ours / SB3: wall time of training (and its CPU time, ``time.process_time``, less
  sensitive to other work on the shared cores), and final (evaluation) return as a
  fraction of the task's maximum (``TaskSpec.fraction_of_max``; Pendulum's raw returns
  are negative).

Hyperparameters are mapped one to one (:func:`sb3_dqn_arguments`, :func:`sb3_ddpg_arguments`).
Differences that remain, by SB3's design: its DQN loss is Huber (smooth L1), ours MSE; its
ε-greedy draws from all actions, ours from the non-greedy ones (thesis figure 3.2); its
OU noise is Euler–Maruyama with dt = 1 (stationary std σ/√(2θ − θ²) = 0.38 against our
exact σ/√(2θ) = 0.37); before ``learning_starts`` (= the batch size, when our first
update happens) SB3 acts uniformly at random, ours with the initial network (+ noise);
SB3 updates on every ``train_freq``-th step of its vectorised env, ours every
``steps_between_updates`` samples — the same here: with ``--envs N``, SB3 makes N gradient
steps every ``train_freq`` steps of its N envs (``gradient_steps=N``), one per
``steps_between_updates`` samples as ours. Gradient clipping of SB3's DQN is
switched off (``max_grad_norm`` huge) to match ours.

Skips (exit 0, one line) when stable-baselines3 is not installed; install it into the
venv only (``.venv/bin/pip install stable-baselines3``), it is not a dependency.

    .venv/bin/python benchmarks/sb3_off_policy.py             # 3 seeds, about 10 minutes
    .venv/bin/python benchmarks/sb3_off_policy.py --quick     # 1 seed, small budgets
    .venv/bin/python benchmarks/sb3_off_policy.py --envs 16   # 16 envs (plants) each side

With ``--envs N`` (default 1) ours runs on N in-process plants (a VecTaskEnv of N, seeded
s, s + 1, …) and SB3 on ``make_vec_env(n_envs=N, seed=s)`` (DummyVecEnv), the same budget
in samples; results go to ``sb3_off_policy.json`` (N = 1) or ``sb3_off_policy_envs<N>.json``.
"""
import argparse
import sys
import time
from pathlib import Path

import common

CASES = {
    # algo: (task, our config, overrides (test_learning_off_policy.OVERRIDES), samples)
    "dqn": ("CartpoleStabShort-v0", "dqnswingupRARE",
            {"activation": "ReLU", "steps_between_updates": 2,
             "steps_between_frozen_network_updates": 1000, "batch_size": 64}, 25_000),
    "ddpg": ("Pendulum-v0", "ddpgswingupRARE",
             {"action_space": [-2.0, 2.0], "activation": "ReLU", "steps_between_updates": 2,
              "batch_size": 128, "target_network_update_factor": 0.01, "l_rate_actor": 1e-3},
             10_000),
}
EVAL_EPISODES = {"dqn": 5, "ddpg": 10}
QUICK = {"seeds": [0], "scale": 0.2}


def discrete_voltages(env, voltages):
    """``env`` with a Discrete(len(voltages)) action space, index i applying voltages[i]."""
    import gymnasium
    import numpy as np

    class DiscreteVoltages(gymnasium.ActionWrapper):
        def __init__(self, inner):
            super().__init__(inner)
            self.action_space = gymnasium.spaces.Discrete(len(voltages))

        def action(self, index):
            return np.array([voltages[int(index)]], dtype=np.float32)
    return DiscreteVoltages(env)


def sb3_dqn_arguments(config, envs=1):
    from intrinsic_reward.nets import ACTIVATIONS
    return {"learning_rate": config["l_rate"], "buffer_size": config["replay_storage_size"],
            "learning_starts": config["batch_size"], "batch_size": config["batch_size"],
            "tau": 1.0, "gamma": config["gamma"],
            "train_freq": config["steps_between_updates"], "gradient_steps": envs,
            "target_update_interval": config["steps_between_frozen_network_updates"],
            "exploration_initial_eps": config["epsilon"],
            "exploration_final_eps": config["epsilon"], "exploration_fraction": 1.0,
            "max_grad_norm": 1e10,
            "policy_kwargs": {"net_arch": list(config["hidden_shape"]),
                              "activation_fn": ACTIVATIONS[config["activation"]]}}


def sb3_ddpg_arguments(config, envs=1):
    import numpy as np
    from stable_baselines3.common.noise import (OrnsteinUhlenbeckActionNoise,
                                                VectorizedActionNoise)

    from intrinsic_reward.nets import ACTIVATIONS
    if config["l_rate_actor"] != config["l_rate_critic"]:
        raise ValueError("SB3's DDPG has one learning rate for actor and critic")
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(1), config["ou_sigma"] * np.ones(1),
                                         theta=config["ou_theta"], dt=1.0)
    if envs > 1:
        noise = VectorizedActionNoise(noise, envs)
    return {"learning_rate": config["l_rate_actor"], "buffer_size": config["replay_storage_size"],
            "learning_starts": config["batch_size"], "batch_size": config["batch_size"],
            "tau": config["target_network_update_factor"], "gamma": config["gamma"],
            "train_freq": config["steps_between_updates"], "gradient_steps": envs,
            "action_noise": noise,
            "policy_kwargs": {"net_arch": list(config["hidden_shape"]),
                              "activation_fn": ACTIVATIONS[config["activation"]]}}


def config_of(algo):
    from rl_agent import config as configs
    _, name, overrides, _ = CASES[algo]
    if algo == "ddpg":
        overrides = dict(overrides, l_rate_critic=overrides["l_rate_actor"])
    return configs.override(configs.load(name), overrides)


def train_ours(algo, config, seed, budget, envs):
    from cartpole_sim import tasks
    task = CASES[algo][0]
    env = tasks.VecTaskEnv(task, envs, seed=seed)
    agent = common.make_agent(algo, config, env, seed)
    samples, training_returns, updates = 0, [], 0
    start, cpu_start = time.perf_counter(), time.process_time()
    while samples < budget:
        result = agent.run_epoch(env)
        samples += result.samples
        updates += int(result.statistics["updates"])
        training_returns += [round(float(r), 2) for r in result.episode_returns]
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return (lambda obs: agent.act_deterministic(obs[None])[0]), {
        "seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2), "samples": samples,
        "updates": updates, "training_returns": training_returns}


def train_sb3(algo, config, seed, budget, envs):
    import gymnasium
    import numpy as np
    from stable_baselines3 import DDPG, DQN
    from stable_baselines3.common.env_util import make_vec_env

    import cartpole_sim.gym_env  # noqa: F401  (registers the task ids)
    cartpole_sim.gym_env.silence_pendulum_version_notice()
    task = CASES[algo][0]
    if algo == "dqn":
        voltages = list(config["actions"])
        vec_env = make_vec_env(lambda: discrete_voltages(gymnasium.make(task), voltages),
                               n_envs=envs, seed=seed)
        model = DQN("MlpPolicy", vec_env, seed=seed, device="cpu", verbose=0,
                    **sb3_dqn_arguments(config, envs))
    else:
        vec_env = make_vec_env(lambda: gymnasium.make(task), n_envs=envs, seed=seed)
        model = DDPG("MlpPolicy", vec_env, seed=seed, device="cpu", verbose=0,
                     **sb3_ddpg_arguments(config, envs))
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=budget)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    returns = [round(r, 2) for monitor in vec_env.envs for r in monitor.get_episode_rewards()]
    vec_env.close()
    if algo == "dqn":
        def act(obs):
            return np.array([voltages[int(model.predict(obs, deterministic=True)[0])]])
    else:
        def act(obs):
            return model.predict(obs, deterministic=True)[0]
    return act, {"seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2),
                 "samples": int(model.num_timesteps),
                 "updates": int(model._n_updates), "training_returns": returns}


def compare(algo, seed, budget, envs=1):
    from cartpole_sim import tasks
    config = config_of(algo)
    spec = tasks.get_task(CASES[algo][0])
    row = {"algo": algo, "task": spec.id, "seed": seed, "envs": envs}
    for name, train in (("ours", train_ours), ("sb3", train_sb3)):
        load = common.load_average()
        act, record = train(algo, config, seed, budget, envs)
        returns = common.evaluate_policy(spec.id, act, EVAL_EPISODES[algo])
        mean = sum(returns) / len(returns)
        record.update(eval_returns=[round(r, 2) for r in returns], eval_mean=round(mean, 2),
                      eval_fraction=round(float(spec.fraction_of_max(mean)), 4),
                      final_training_return=round(common.median(
                          record["training_returns"][-5:]), 2),
                      samples_per_s=round(record["samples"] / record["seconds"], 1),
                      load_average_1min_before=load)
        row[name] = record
        print(f"  {algo} seed {seed} {name}: {record['samples']} samples, {record['updates']} "
              f"updates in {record['seconds']:.1f} s, {record['cpu_seconds']:.1f} s CPU "
              f"({record['samples_per_s']:,.0f}/s), "
              f"eval return {mean:.1f} ({record['eval_fraction']:.3f} of max)", flush=True)
    ours, sb3 = row["ours"], row["sb3"]
    row.update(common.speed_ratios(ours, sb3))
    row["return_fraction_ratio"] = (round(ours["eval_fraction"] / sb3["eval_fraction"], 3)
                                    if sb3["eval_fraction"] > 0 else None)
    return row


def summary(rows, algo):
    mine = [r for r in rows if r["algo"] == algo]
    if not mine:
        return None

    def med(key, side=None):
        return common.median([(r[side] if side else r)[key] for r in mine
                              if (r[side] if side else r)[key] is not None])
    return {"seeds": len(mine), "time_ratio": med("time_ratio"),
            "cpu_time_ratio": med("cpu_time_ratio"),
            "time_per_sample_ratio": med("time_per_sample_ratio"),
            "return_fraction_ratio": med("return_fraction_ratio"),
            "ours_eval_mean": med("eval_mean", "ours"), "sb3_eval_mean": med("eval_mean", "sb3"),
            "ours_seconds": med("seconds", "ours"), "sb3_seconds": med("seconds", "sb3")}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--algos", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--scale", type=float, default=1.0, help="multiplies the budgets")
    parser.add_argument("--quick", action="store_true", help="1 seed, budgets x 0.2")
    parser.add_argument("--envs", type=int, default=1, help="envs (plants) per run, both sides")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    if common.skipped_without_sb3("sb3_off_policy"):
        return 0
    if args.quick:
        args.seeds, args.scale = QUICK["seeds"], QUICK["scale"]
    common.use_one_thread()
    import stable_baselines3
    start, load_before = time.monotonic(), common.load_average()
    rows = [compare(algo, seed, int(CASES[algo][3] * args.scale), args.envs)
            for algo in args.algos for seed in args.seeds]
    totals = {algo: summary(rows, algo) for algo in args.algos}
    print()
    common.print_table(
        ("algo", "seeds", "ours s", "sb3 s", "time ratio", "cpu ratio", "ours eval",
         "sb3 eval", "return ratio"),
        [(a, t["seeds"], f"{t['ours_seconds']:.1f}", f"{t['sb3_seconds']:.1f}",
          f"{t['time_ratio']:.2f}", f"{t['cpu_time_ratio']:.2f}", f"{t['ours_eval_mean']:.1f}",
          f"{t['sb3_eval_mean']:.1f}",
          "" if t["return_fraction_ratio"] is None else f"{t['return_fraction_ratio']:.2f}")
         for a, t in totals.items()])
    result = {"benchmark": "sb3_off_policy", "stable_baselines3": stable_baselines3.__version__,
              "quick": args.quick, "scale": args.scale, "envs": args.envs,
              "budgets": {a: int(CASES[a][3] * args.scale) for a in args.algos},
              "command": "python " + " ".join([str(Path(sys.argv[0]).as_posix())] + sys.argv[1:]),
              "seconds": round(time.monotonic() - start, 1),
              "load_average_1min_before": load_before, "summary": totals, "rows": rows}
    if not args.no_write:
        common.write_results("sb3_off_policy" + (f"_envs{args.envs}" if args.envs > 1 else ""),
                             result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
