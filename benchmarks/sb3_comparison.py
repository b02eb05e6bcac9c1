"""Our PPO (config ppoSwingupNormal3) against Stable-Baselines3's PPO, side by side in one
run: same task (CartpoleStabShort-v0), same sample budget, same seeds, same number of
envs; then each final policy is evaluated deterministically on the same episodes.

- Ours: :class:`rl_agent.algorithms.ppo.PPO` on our :class:`cartpole_sim.tasks.VecTaskEnv` directly
  (``make_task_env(..., "local", seed)``, what ``ros2 run rl_agent train -p
  transport:=local`` uses); epochs of whole episodes until the budget is reached (the last
  epoch may overshoot it).
- SB3: ``stable_baselines3.PPO`` on ``gymnasium.make(task)`` (our Gymnasium adapter) in a
  ``DummyVecEnv`` of Monitor-wrapped envs; ``learn(total_timesteps=budget)`` (rounded up
  to whole rollouts of ``n_steps`` × envs). Env i is seeded ``seed + i`` on both sides,
  so both see the same sequence of start states.
- Evaluation: ``common.evaluate_policy`` (the adapter, episodes seeded 10000, 10001, …).

Hyperparameter mapping and differences: :data:`SB3_FROM_OURS` and docs/benchmarks.md.
The run skips (exit 0, one line) when stable-baselines3 is not installed; install it into
the venv only (``.venv/bin/pip install stable-baselines3``), it is not a dependency.

    .venv/bin/python benchmarks/sb3_comparison.py                 # 3 seeds x 100k samples
    .venv/bin/python benchmarks/sb3_comparison.py --quick         # 1 seed x 10k samples
    .venv/bin/python benchmarks/sb3_comparison.py --envs 16       # 16 envs (plants) each side

With ``--envs N`` above 8, ours collects N episodes per update (episodes_per_update = N,
so no plant idles) and SB3's rollout is scaled alike (n_steps = 768 · N/8 / N per env,
the same samples per update); results go to ``sb3_comparison_envs<N>.json``.
"""
import argparse
import math
import sys
import time

import common

TASK = "CartpoleStabShort-v0"
ALGO = "ppo"
# SB3 collects a fixed n_steps per update, ours 8 whole episodes (300 samples at the start
# of a stabilisation run, up to 16000 when episodes last): over a 100k-sample run our mean
# epoch had 700-820 samples (126-142 updates), so n_steps = 768 gives SB3 as many updates.
SB3_N_STEPS = 768
SB3_MAX_GRAD_NORM = 0.0   # 0: no gradient clipping, as ours (SB3's default is 0.5)
FINAL_EPISODES = 8        # "final training return": median of the last 8 training episodes
QUICK = {"seeds": [0], "samples": 10_000, "eval_episodes": 2}
# SB3 argument <- our config key (ppoSwingupNormal3), as mapped by sb3_arguments()
SB3_FROM_OURS = {
    "gamma": "gamma", "gae_lambda": "lambda_", "clip_range": "eps_ppo",
    "n_epochs": "policy_epochs", "batch_size": "mini_batch_size",
    "learning_rate": "l_rate_actor (SB3 has one optimizer for pi and vf)",
    "policy_kwargs.net_arch.pi": "actor_shape", "policy_kwargs.net_arch.vf": "critic_shape",
    "policy_kwargs.activation_fn (pi)": "activation_actor",
    "critic activation (vf)": "activation_critic (custom policy class, below)",
    "policy_kwargs.log_std_init": "init_log_std",
    "policy_kwargs.optimizer_kwargs.weight_decay": "weight_decay_actor (applies to vf too)",
    "n_steps": "episodes_per_update (8 whole episodes; SB3: a fixed SB3_N_STEPS)",
    "max_grad_norm": "none in ours: off (inf) unless --sb3-max-grad-norm",
    "ent_coef": "none in ours: 0",
}


def split_activation_policy(actor_activation, critic_activation):
    """SB3's ``MlpPolicy`` with ``critic_activation`` in the value network (SB3 has one
    ``activation_fn`` for both networks, ours one per network); the policy network keeps
    ``actor_activation``, given to SB3 as ``activation_fn``."""
    from stable_baselines3.common.policies import ActorCriticPolicy
    from torch import nn

    from intrinsic_reward.nets import ACTIVATIONS
    actor_type, critic_type = ACTIVATIONS[actor_activation], ACTIVATIONS[critic_activation]

    class SplitActivationPolicy(ActorCriticPolicy):
        def _build_mlp_extractor(self):
            super()._build_mlp_extractor()
            self.mlp_extractor.value_net = nn.Sequential(*(
                critic_type() if isinstance(layer, actor_type) else layer
                for layer in self.mlp_extractor.value_net))
    return SplitActivationPolicy


def sb3_arguments(config, n_steps, max_grad_norm):
    """Keyword arguments of ``stable_baselines3.PPO`` mapped from our config; a
    ``max_grad_norm`` of 0 turns SB3's gradient clipping off (ours has none)."""
    from intrinsic_reward.nets import ACTIVATIONS
    policy = split_activation_policy(config["activation_actor"], config["activation_critic"])
    return {
        "policy": policy, "n_steps": n_steps, "batch_size": config["mini_batch_size"],
        "n_epochs": config["policy_epochs"], "gamma": config["gamma"],
        "gae_lambda": config["lambda_"], "clip_range": config["eps_ppo"],
        "learning_rate": config["l_rate_actor"], "ent_coef": 0.0,
        "max_grad_norm": max_grad_norm if max_grad_norm > 0 else math.inf,
        "policy_kwargs": {
            "net_arch": {"pi": list(config["actor_shape"]), "vf": list(config["critic_shape"])},
            "activation_fn": ACTIVATIONS[config["activation_actor"]],
            "log_std_init": config["init_log_std"],
            "optimizer_kwargs": {"weight_decay": config["weight_decay_actor"]}},
        "device": "cpu", "verbose": 0}


def train_ours(config, seed, envs, budget):
    """Our PPO until ``budget`` samples; (deterministic act of one obs, run record)."""
    from cartpole_sim.plant_client import make_task_env
    env = make_task_env(TASK, common.plant_names(envs), "local", seed)
    agent = common.make_agent(ALGO, config, env, seed)
    curve, training_returns, samples = [], [], 0
    start, cpu_start = time.perf_counter(), time.process_time()
    while samples < budget:
        result = agent.run_epoch(env)
        samples += result.samples
        curve.append({"samples": samples, "return_mean": round(float(
            result.episode_returns.mean()), 2), "episodes": len(result.episode_returns)})
        training_returns += [round(float(r), 2) for r in result.episode_returns]
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    return (lambda obs: agent.act_deterministic(obs[None])[0]), {
        "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2),
        "samples": samples, "updates": len(curve),
        "curve": curve, "training_returns": training_returns}


def train_sb3(config, seed, envs, budget, n_steps, max_grad_norm):
    """SB3's PPO for ``budget`` timesteps; (deterministic act of one obs, run record)."""
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    import cartpole_sim.gym_env  # noqa: F401  (registers the task ids)
    vec_env = make_vec_env(lambda: gymnasium.make(TASK), n_envs=envs, seed=seed)
    arguments = sb3_arguments(config, n_steps, max_grad_norm)
    model = PPO(arguments.pop("policy"), vec_env, seed=seed, **arguments)
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=budget)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    episodes = sorted((time_, reward) for monitor in vec_env.envs   # Monitor-wrapped
                      for time_, reward in zip(monitor.get_episode_times(),
                                               monitor.get_episode_rewards()))
    vec_env.close()
    return (lambda obs: model.predict(obs, deterministic=True)[0]), {
        "seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2),
        "samples": int(model.num_timesteps),
        "updates": int(model.num_timesteps // (n_steps * envs)),
        "training_returns": [round(reward, 2) for _, reward in episodes]}


def compare_seed(config, seed, args):
    """Both implementations on one seed (ours first, then SB3), evaluated alike."""
    row = {"seed": seed}
    for name, train in (("ours", lambda: train_ours(config, seed, args.envs, args.samples)),
                        ("sb3", lambda: train_sb3(config, seed, args.envs, args.samples,
                                                  args.n_steps, args.sb3_max_grad_norm))):
        load = common.load_average()
        act, record = train()
        returns = common.evaluate_policy(TASK, act, args.eval_episodes)
        record.update(eval_returns=[round(r, 2) for r in returns],
                      final_training_return=round(common.median(
                          record["training_returns"][-FINAL_EPISODES:]), 2),
                      eval_mean=round(sum(returns) / len(returns), 2),
                      samples_per_s=round(record["samples"] / record["seconds"], 1),
                      load_average_1min_before=load)
        row[name] = record
        print(f"  seed {seed} {name}: {record['samples']} samples in {record['seconds']:.0f} s "
              f"({record['samples_per_s']:,.0f}/s), eval return {record['eval_mean']:.0f}",
              flush=True)
    ours, sb3 = row["ours"], row["sb3"]
    row.update(common.speed_ratios(ours, sb3))
    row["return_ratio"] = (round(ours["eval_mean"] / sb3["eval_mean"], 3)
                           if sb3["eval_mean"] > 0 else None)
    return row


def summary(rows):
    def med(key, side=None):
        values = [(r[side][key] if side else r[key]) for r in rows]
        values = [v for v in values if v is not None]
        return round(common.median(values), 3) if values else None
    return {"median_time_ratio": med("time_ratio"), "median_cpu_time_ratio": med("cpu_time_ratio"),
            "median_time_per_sample_ratio": med("time_per_sample_ratio"),
            "median_return_ratio": med("return_ratio"),
            "ratio_of_mean_eval_returns": round(
                sum(r["ours"]["eval_mean"] for r in rows)
                / max(sum(r["sb3"]["eval_mean"] for r in rows), 1e-9), 3),
            "ours_median_eval_return": med("eval_mean", "ours"),
            "sb3_median_eval_return": med("eval_mean", "sb3"),
            "ours_median_samples_per_s": med("samples_per_s", "ours"),
            "sb3_median_samples_per_s": med("samples_per_s", "sb3")}


def print_rows(rows, totals):
    headers = ("seed", "ours s", "sb3 s", "time ours/sb3", "cpu ours/sb3", "ours samples/s",
               "sb3 samples/s",
               "ours return", "sb3 return", "return ours/sb3")
    table = [(r["seed"], f"{r['ours']['seconds']:.0f}", f"{r['sb3']['seconds']:.0f}",
              f"{r['time_ratio']:.2f}", f"{r['cpu_time_ratio']:.2f}",
              f"{r['ours']['samples_per_s']:,.0f}",
              f"{r['sb3']['samples_per_s']:,.0f}", f"{r['ours']['eval_mean']:.0f}",
              f"{r['sb3']['eval_mean']:.0f}",
              "-" if r["return_ratio"] is None else f"{r['return_ratio']:.2f}") for r in rows]
    print()
    common.print_table(headers, table)
    print(f"median time ratio ours/SB3 {totals['median_time_ratio']} (CPU time "
          f"{totals['median_cpu_time_ratio']}), median return ratio "
          f"{totals['median_return_ratio']} (max return 20000)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--samples", type=int, default=100_000, help="budget per run")
    parser.add_argument("--envs", type=int, default=1, help="envs (plants) per run, both sides")
    parser.add_argument("--n-steps", type=int, default=SB3_N_STEPS, help="SB3 rollout length")
    parser.add_argument("--sb3-max-grad-norm", type=float, default=SB3_MAX_GRAD_NORM,
                        help="SB3 gradient clipping; 0 = off, like ours (default 0; SB3's "
                             "own default is 0.5)")
    parser.add_argument("--eval-episodes", type=int, default=4)
    parser.add_argument("--quick", action="store_true", help="1 seed x 10k samples, no JSON")
    args = parser.parse_args(argv)
    if common.skipped_without_sb3("sb3_comparison"):
        return 0
    if args.quick:
        args.seeds, args.samples = QUICK["seeds"], QUICK["samples"]
        args.eval_episodes = QUICK["eval_episodes"]
    common.use_one_thread()
    import stable_baselines3
    config = common.load_config(ALGO)
    if args.envs > config["episodes_per_update"]:
        scale = args.envs / config["episodes_per_update"]
        config = common.load_config(ALGO, episodes_per_update=args.envs)
        if args.n_steps == SB3_N_STEPS:
            args.n_steps = math.ceil(SB3_N_STEPS * scale / args.envs)
    start = time.monotonic()
    rows = [compare_seed(config, seed, args) for seed in args.seeds]
    totals = summary(rows)
    print_rows(rows, totals)
    if args.quick:
        return 0
    sb3 = {k: (v.__name__ if isinstance(v, type) else v) for k, v in
           sb3_arguments(config, args.n_steps, args.sb3_max_grad_norm).items()}
    sb3["max_grad_norm"] = args.sb3_max_grad_norm or None     # None: clipping off
    sb3["policy_kwargs"] = {k: (v.__name__ if isinstance(v, type) else v)
                            for k, v in sb3["policy_kwargs"].items()}
    common.write_results("sb3_comparison" + (f"_envs{args.envs}" if args.envs > 1 else ""), {
        "benchmark": "sb3_comparison", "task": TASK, "config": config["name"],
        "stable_baselines3": stable_baselines3.__version__, "samples_budget": args.samples,
        "envs": args.envs, "seeds": args.seeds, "eval_episodes": args.eval_episodes,
        "evaluation_seeds_from": common.EVALUATION_SEED,
        "ours_side": "rl_agent.algorithms.ppo.PPO on cartpole_sim VecTaskEnv (make_task_env local)",
        "sb3_side": "stable_baselines3.PPO on gymnasium.make(task) (our adapter), DummyVecEnv",
        "our_config": {k: v for k, v in config.items()}, "sb3_arguments": sb3,
        "mapping": SB3_FROM_OURS,
        "command": common.command_line(__file__, argv),
        "seconds": round(time.monotonic() - start, 1), "summary": totals, "runs": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
