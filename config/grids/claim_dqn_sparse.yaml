# Thesis §7.5–7.6's claim at its budget (issue 14): "intrinsic rewards make DQN find the
# sparse reward (Prediction Error first)". DQN (dqnswingupRARE) without, with Prediction
# Error and with Surprisal (C = 0.5) on CartpoleSwingShortSparse-v0, 3000 episodes per
# run, 4 seeds; the report gives perceived and shadow (dense) returns.
#   nohup .venv/bin/ros2 run rl_agent experiment config/grids/claim_dqn_sparse.yaml \
#       > docs/results/claim_dqn_sparse.log 2>&1 &
out: ../../docs/results/claim_dqn_sparse
algorithms: [dqn]
intrinsic: [none, prediction_error, surprisal]
tasks: [CartpoleSwingShortSparse-v0]
seeds: [0, 1, 2, 3]
episodes: 3000
parallel: 2
plants: 2
