"""rl_agent: the agent. DQN, DDPG, TRPO, PPO (``algorithms``), the train / run nodes,
recording (``recording``) and analysis (``analysis``)."""
