# First reduced-budget reproduction of the thesis's main comparison (issue 6): all four
# algorithms x {none, prediction error, surprisal} on the stabilisation and the sparse
# swing-up task, 4 seeds. 10 epochs per run (TRPO/PPO with 2 episodes per epoch) is far
# below the thesis's 1500: it shows the pipeline and the early learning phase only.
#   ros2 run rl_agent experiment config/grids/thesis_table_small.yaml
out: ../../docs/results/thesis_table_small
algorithms: [trpo, ppo, dqn, ddpg]
intrinsic: [none, prediction_error, surprisal]
tasks: [CartpoleStabShort-v0, CartpoleSwingShortSparse-v0]
seeds: [0, 1, 2, 3]
epochs: 10
parallel: 2
plants: 2
config:
  trpo: {episodes_per_update: 2}
  ppo: {episodes_per_update: 2}
