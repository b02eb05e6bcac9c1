# Thesis appendix A, ddpgswingupRARE (keys and values as in the thesis).
ddpgswingupRARE:
  algorithm: "ddpg"
  action_space: [-5.0, 5.0]
  batch_size: 200
  steps_between_frozen_network_updates: 5000
  replay_storage_size: 50000
  l_rate_actor: 0.0001
  l_rate_critic: 0.001
  optimizer: "Adam"
  gamma: 0.99
  activation: "Hardtanh"
  target_network_update_factor: 0.001
  steps_between_updates: 10
