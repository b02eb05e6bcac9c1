# Issue 5 "effect" (thesis §7.2): DDPG with Prediction Error against plain DDPG on the
# stabilisation task, 4 seeds, reduced budget (300 epochs). ddpgswingupRARE as in the
# thesis does not learn at such a budget (600 epochs: 18 k samples, return 134), so this
# grid uses the faster settings of the learning tests: ReLU (thesis §6.3's choice), an
# update every 2 steps, τ = 0.01, actor learning rate 1e-3. intrinsic_scale 0.5.
#   ros2 run rl_agent experiment config/grids/effect_ddpg_stab.yaml
out: ../../docs/results/effect_ddpg_stab
algorithms: [ddpg]
intrinsic: [none, prediction_error]
tasks: [CartpoleStabShort-v0]
seeds: [0, 1, 2, 3]
epochs: 300
parallel: 2
plants: 2
config:
  ddpg: {activation: ReLU, steps_between_updates: 2, target_network_update_factor: 0.01,
         l_rate_actor: 0.001}
