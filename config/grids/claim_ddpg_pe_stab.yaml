# Thesis §7.2's claim at its budget (issue 14): "DDPG with Prediction Error converges faster
# on stabilisation". DDPG (ddpgswingupRARE, the thesis's parameters) with and without
# Prediction Error (C = 0.5) on CartpoleStabShort-v0, 1500 episodes per run, 4 seeds.
#   nohup .venv/bin/ros2 run rl_agent experiment config/grids/claim_ddpg_pe_stab.yaml \
#       > docs/results/claim_ddpg_pe_stab.log 2>&1 &
out: ../../docs/results/claim_ddpg_pe_stab
algorithms: [ddpg]
intrinsic: [none, prediction_error]
tasks: [CartpoleStabShort-v0]
seeds: [0, 1, 2, 3]
episodes: 1500
parallel: 2
plants: 2
