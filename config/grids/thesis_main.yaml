# The thesis's main table at its budget (issue 14): all four algorithms x {none, prediction
# error, surprisal} on the stabilisation and the dense swing-up, 4 seeds, 1500 episodes per
# run (the budget in episodes: TRPO 150 epochs of 10, PPO 188 of 8, DQN/DDPG 750 of one
# episode per plant; the report gives samples too). Long: run it in the background,
#   nohup .venv/bin/ros2 run rl_agent experiment config/grids/thesis_main.yaml \
#       > docs/results/thesis_main.log 2>&1 &
# and start the same command again after a stop: finished runs are skipped, the others
# resume from their checkpoints. The sparse swing-up (3000 episodes) is thesis_main_sparse.yaml.
out: ../../docs/results/thesis_main
algorithms: [trpo, ppo, dqn, ddpg]
intrinsic: [none, prediction_error, surprisal]
tasks: [CartpoleStabShort-v0, CartpoleSwingShort-v0]
seeds: [0, 1, 2, 3]
episodes: 1500
parallel: 2
plants: 2
