# Issue 5 "effect" (thesis §7.5–7.6): DQN on the sparse swing-up with and without each
# intrinsic method, perceived and shadow returns, 4 seeds, reduced budget (1000 epochs of
# the thesis's 1500; dqnswingupRARE; intrinsic_scale 0.5).
#   ros2 run rl_agent experiment config/grids/effect_dqn_sparse.yaml
out: ../../docs/results/effect_dqn_sparse
algorithms: [dqn]
intrinsic: [none, prediction_error, surprisal]
tasks: [CartpoleSwingShortSparse-v0]
seeds: [0, 1, 2, 3]
epochs: 1000
parallel: 2
plants: 2
