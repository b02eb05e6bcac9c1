"""The off-policy update itself: one DQN update (dqnswingupRARE, batch 128) and one DDPG
update (ddpgswingupRARE, batch 200), the thesis's 2-layer 64-64 MLPs, one torch thread.

Anchor in the same run: the textbook update as this project had it before issue 14
(``nn.Sequential`` called per layer, the loss differentiated by autograd, ``.backward()``
into ``.grad``, ``torch.optim.Adam(fused=True)``). Both start from the same networks and
see the same batches, so the script also checks that the losses agree to float rounding
over ``--check-updates`` updates. Where the time goes: the agent's update split into its
phases (targets, forward, gradient, Adam, soft updates), and the share of its matrix
products, measured alone on the same shapes.

    .venv/bin/python benchmarks/update_speed.py            # ~1 minute
    .venv/bin/python benchmarks/update_speed.py --quick    # ~15 s
"""
import argparse
import copy
import sys
import time

import common

CONFIGS = {"dqn": "dqnswingupRARE", "ddpg": "ddpgswingupRARE"}
OBS_SIZE = 6                  # the swing-up's observation (x, sin θ, cos θ, ẋ, θ̇ + time)


def textbook_dqn(agent):
    """The update before issue 14, on copies of the agent's networks."""
    import torch

    from rl_agent.algorithms.dqn import dqn_target, td_loss
    cfg, q, q_target = agent.config, copy.deepcopy(agent.q), copy.deepcopy(agent.q_target)
    sequential = torch.nn.Sequential.forward      # a module call per layer, as before
    optimizer = torch.optim.Adam(q.parameters(), lr=cfg["l_rate"], fused=True)

    def update(batch):
        with torch.no_grad():
            y = dqn_target(batch.rewards, sequential(q_target, batch.next_obs),
                           batch.terminated, cfg["gamma"])
        taken = sequential(q, batch.obs).gather(1, batch.actions[:, None]).squeeze(1)
        loss = td_loss(taken, y, cfg["criterion"])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return [float(loss.detach())]
    return update


def textbook_ddpg(agent):
    import torch

    from rl_agent.algorithms.ddpg import ddpg_target
    cfg = agent.config
    actor, critic = (copy.deepcopy(m) for m in (agent.actor, agent.critic))
    actor_target, critic_target = (copy.deepcopy(m) for m in (agent.actor_target,
                                                              agent.critic_target))
    sequential = torch.nn.Sequential.forward      # a module call per layer, as before

    def q_of(net, obs, actions):
        return sequential(net.net, torch.cat([obs, actions], dim=1)).squeeze(1)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=cfg["l_rate_actor"], fused=True)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=cfg["l_rate_critic"],
                                        fused=True)

    def update(batch):
        with torch.no_grad():
            y = ddpg_target(batch.rewards, q_of(critic_target, batch.next_obs, sequential(
                actor_target, batch.next_obs)), batch.terminated, cfg["gamma"])
        critic_loss = ((y - q_of(critic, batch.obs, batch.actions)) ** 2).mean()
        critic_optimizer.zero_grad()
        critic_loss.backward()
        critic_optimizer.step()
        actor_loss = -q_of(critic, batch.obs, sequential(actor, batch.obs)).mean()
        actor_optimizer.zero_grad()
        actor_loss.backward()
        actor_optimizer.step()
        with torch.no_grad():                 # a lerp_ per tensor, as before
            for target, source in ((critic_target, critic), (actor_target, actor)):
                for theta_target, theta in zip(target.parameters(), source.parameters()):
                    theta_target.lerp_(theta, cfg["target_network_update_factor"])
        return [float(critic_loss.detach()), float(actor_loss.detach())]
    return update


def make_agent(algo, seed):
    import numpy as np

    from rl_agent import config as configs
    from rl_agent.algorithms.registry import ALGORITHM_CLASSES
    agent = ALGORITHM_CLASSES[algo](configs.load(CONFIGS[algo]), OBS_SIZE, seed=seed)
    rng = np.random.default_rng(seed)
    n = agent.config["replay_storage_size"]
    actions = rng.integers(0, 5, n) if algo == "dqn" else rng.uniform(-1, 1, (n, 1))
    agent.buffer.add(rng.normal(size=(n, OBS_SIZE)), actions, rng.normal(size=n),
                     rng.normal(size=(n, OBS_SIZE)), np.zeros(n), rng.random(n) < 0.01)
    return agent


def losses_of(algo, statistics):
    return [statistics["loss"]] if algo == "dqn" else [statistics["critic_loss"],
                                                       statistics["actor_loss"]]


def agreement(algo, updates, seed):
    """The largest relative difference of the losses over ``updates`` updates."""
    agent = make_agent(algo, seed)
    textbook = (textbook_dqn if algo == "dqn" else textbook_ddpg)(agent)
    worst = 0.0
    for _ in range(updates):
        batch = agent.buffer.sample(agent.config["batch_size"], agent.generator)
        for mine, theirs in zip(losses_of(algo, agent.update(batch, batch.rewards)),
                                textbook(batch)):
            worst = max(worst, abs(mine - theirs) / max(abs(theirs), 1e-12))
    return worst


def time_per_call(function, batches, rounds):
    """Median over ``rounds`` of the mean µs per call over ``batches``."""
    per_round = []
    for _ in range(rounds):
        start = time.perf_counter()
        for batch in batches:
            function(batch)
        per_round.append((time.perf_counter() - start) / len(batches) * 1e6)
    return common.median(per_round), per_round


def gemm_share(agent, algo, repeats=2000):
    """µs of the update's matrix products alone (the same shapes, one after the other)."""
    import torch
    batch = agent.config["batch_size"]
    hidden = agent.config["hidden_shape"]
    inputs = OBS_SIZE + (0 if algo == "dqn" else 1)
    outputs = 5 if algo == "dqn" else 1
    widths = [inputs, *hidden, outputs]
    layers = list(zip(widths[:-1], widths[1:]))
    # DQN: 2 forwards, one backward; DDPG: 5 forwards (two targets, critic, actor, critic on
    # μ), the critic's backward with and without parameters, the actor's backward
    forwards, backwards = (2, 1) if algo == "dqn" else (5, 2)
    shapes = []
    for n_in, n_out in layers:
        shapes += [(batch, n_in, n_out)] * forwards                   # x Wᵀ
        shapes += [(n_out, batch, n_in)] * backwards                   # gᵀ x
    for n_in, n_out in layers[1:]:
        shapes += [(batch, n_out, n_in)] * (backwards + (0 if algo == "dqn" else 1))   # g W
    tensors = [(torch.randn(m, k), torch.randn(k, n)) for m, k, n in shapes]
    start = time.perf_counter()
    for _ in range(repeats):
        for a, b in tensors:
            a.mm(b)
    return (time.perf_counter() - start) / repeats * 1e6, len(shapes)


def phases(agent, algo, batches):
    """The agent's update split by ``time.perf_counter`` marks around each phase."""
    import torch

    from rl_agent.algorithms.ddpg import ddpg_target, soft_update
    from rl_agent.algorithms.dqn import dqn_target, td_loss_gradient
    totals = {}
    marks = []

    def mark(name):
        marks.append((name, time.perf_counter()))
    cfg = agent.config
    with torch.no_grad():
        for batch in batches:
            marks.clear()
            mark("start")
            if algo == "dqn":
                y = dqn_target(batch.rewards, agent.q_target(batch.next_obs), batch.terminated,
                               cfg["gamma"])
                mark("target")
                q_all, kept = agent.q.forward_keeping(batch.obs)
                q = q_all.gather(1, batch.actions[:, None]).squeeze(1)
                mark("forward")
                grad = torch.zeros_like(q_all).scatter_(1, batch.actions[:, None],
                                                        td_loss_gradient(q, y, "MSE")[:, None])
                grads = agent.q.backward(kept, grad)[0]
                mark("gradient")
                agent.optimizer.step(grads)
                mark("adam")
            else:
                n = len(batch.rewards)
                next_q = agent.critic_target(batch.next_obs, agent.actor_target(batch.next_obs))
                y = ddpg_target(batch.rewards, next_q, batch.terminated, cfg["gamma"])
                mark("target")
                q, kept = agent.critic.forward_keeping(batch.obs, batch.actions)
                mark("forward")
                grads = agent.critic.backward(kept, (q - y) * (2.0 / n))[0]
                mark("gradient")
                agent.critic_optimizer.step(grads)
                mark("adam")
                mu, actor_kept = agent.actor.forward_keeping(batch.obs)
                q_mu, critic_kept = agent.critic.forward_keeping(batch.obs, mu)
                mark("forward")
                _, grad_a = agent.critic.backward(critic_kept, torch.full_like(q_mu, -1.0 / n),
                                                  parameters=False, action_grad=True)
                grads = agent.actor.backward(actor_kept, grad_a)[0]
                mark("gradient")
                agent.actor_optimizer.step(grads)
                mark("adam")
                soft_update(*agent.targets_and_sources, cfg["target_network_update_factor"])
                mark("soft updates")
            for (_, before), (name, after) in zip(marks, marks[1:]):
                totals[name] = totals.get(name, 0.0) + after - before
    return {name: round(seconds / len(batches) * 1e6, 1) for name, seconds in totals.items()}


def measure(algo, batches_per_round, rounds, check_updates, seed):
    agent = make_agent(algo, seed)
    textbook = (textbook_dqn if algo == "dqn" else textbook_ddpg)(agent)
    batches = [agent.buffer.sample(agent.config["batch_size"], agent.generator)
               for _ in range(batches_per_round)]

    def ours(batch):
        return agent.update(batch, batch.rewards)
    for function in (ours, textbook):             # warm-up
        time_per_call(function, batches[:50], 1)
    timed = {"ours": [], "textbook": []}
    for _ in range(rounds):                       # alternate, so drift hits both alike
        timed["ours"].append(time_per_call(ours, batches, 1)[0])
        timed["textbook"].append(time_per_call(textbook, batches, 1)[0])
    gemm_us, gemm_count = gemm_share(agent, algo)
    return {
        "algo": algo, "config": CONFIGS[algo], "batch_size": agent.config["batch_size"],
        "hidden_shape": agent.config["hidden_shape"],
        "ours_us": round(common.median(timed["ours"]), 1),
        "textbook_us": round(common.median(timed["textbook"]), 1),
        "ours_rounds_us": [round(v, 1) for v in timed["ours"]],
        "textbook_rounds_us": [round(v, 1) for v in timed["textbook"]],
        "speed_up": round(common.median(timed["textbook"]) / common.median(timed["ours"]), 2),
        "phases_us": phases(agent, algo, batches),
        "matrix_products_us": round(gemm_us, 1), "matrix_products": gemm_count,
        "largest_relative_loss_difference": agreement(algo, check_updates, seed + 1),
        "check_updates": check_updates,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--batches", type=int, default=500, help="updates per round")
    parser.add_argument("--check-updates", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.batches, args.check_updates = 3, 100, 50
    common.use_one_thread()
    load = common.load_average()
    start = time.time()
    cells = [measure(algo, args.batches, args.rounds, args.check_updates, args.seed)
             for algo in CONFIGS]
    common.print_table(
        ["algo", "batch", "textbook µs", "ours µs", "speed-up", "matrix products µs",
         "phases µs", "max rel. loss diff"],
        [[c["algo"], c["batch_size"], c["textbook_us"], c["ours_us"], f"×{c['speed_up']}",
          f"{c['matrix_products_us']} ({c['matrix_products']})",
          ", ".join(f"{k} {v}" for k, v in c["phases_us"].items()),
          f"{c['largest_relative_loss_difference']:.1e}"] for c in cells])
    common.write_results("update_speed", {
        "benchmark": "update_speed", "command": common.command_line(__file__, argv),
        "seed": args.seed, "rounds": args.rounds, "updates_per_round": args.batches,
        "seconds": round(time.time() - start, 1), "load_average_1min_before": load,
        "machine": common.machine(), "cells": cells})
    return 0


if __name__ == "__main__":
    sys.exit(main())
