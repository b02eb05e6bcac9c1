# Thesis appendix A, the TRPO block (its name did not survive in the thesis text; the
# keys and values below are the thesis's own). `step_number` is kept for fidelity.
trpoSwingup:
  algorithm: "trpo"
  step_number: 1
  max_episodes: 1500
  action_space: [-24.0, 24.0]
  episodes_per_update: 10
  actor_shape: [64, 64]
  l_rate_critic: 0.001
  optimizer: "Adam"
  gamma: 0.99
  activation_actor: "ReLU"
  activation_critic: "ReLU"
  alpha: 0.8
  max_j: 10
  delta: 0.01
  train_v_iters: 80
  lambda_: 0.97
  damping: 0.01
  l2_reg: 0.001
