# Thesis appendix A, dqnswingupRARE. The thesis lists `steps_between_updates` twice
# (1, then 10); YAML keeps the last, and thesis §3.2.1 says "we only update the policy
# network every ten steps", so it appears once here, as 10.
dqnswingupRARE:
  algorithm: "dqn"
  batch_size: 128
  steps_between_frozen_network_updates: 5000
  replay_storage_size: 50000
  epsilon: 0.1
  actions: [-5.0, -1.0, 0.0, 1.0, 5.0]
  l_rate: 0.001
  optimizer: "Adam"
  gamma: 0.99
  activation: "Hardtanh"
  criterion: "MSE"
  steps_between_updates: 10
