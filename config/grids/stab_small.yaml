# A small grid: TRPO and PPO, with and without Prediction Error, two seeds.
# ros2 run rl_agent experiment config/grids/stab_small.yaml
out: ../../experiments/stab_small
algorithms: [trpo, ppo]
intrinsic: [none, prediction_error]
tasks: [CartpoleStabShort-v0]
seeds: [0, 1]
epochs: 30
parallel: 2
plants: 4
