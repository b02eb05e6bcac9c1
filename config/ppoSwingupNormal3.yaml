# Thesis appendix A, ppoSwingupNormal3 (keys and values as in the thesis).
ppoSwingupNormal3:
  algorithm: "ppo"
  action_space: [-5.0, 5.0]
  episodes_per_update: 8
  actor_shape: [64, 64]
  l_rate_critic: 0.001
  optimizer: "Adam"
  gamma: 0.99
  activation_actor: "Hardtanh"
  activation_critic: "ReLU"
  train_v_iters: 80
  lambda_: 0.95
  l2_reg: 0.001
  weight_decay_actor: 0.0001
  policy_epochs: 4
  eps_ppo: 0.1
  mini_batch_size: 64
