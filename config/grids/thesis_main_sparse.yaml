# The thesis's main table, sparse swing-up at its budget of 3000 episodes (issue 14): all
# four algorithms x {none, prediction error, surprisal}, 4 seeds. Same use as
# thesis_main.yaml:
#   nohup .venv/bin/ros2 run rl_agent experiment config/grids/thesis_main_sparse.yaml \
#       > docs/results/thesis_main_sparse.log 2>&1 &
out: ../../docs/results/thesis_main_sparse
algorithms: [trpo, ppo, dqn, ddpg]
intrinsic: [none, prediction_error, surprisal]
tasks: [CartpoleSwingShortSparse-v0]
seeds: [0, 1, 2, 3]
episodes: 3000
parallel: 2
plants: 2
