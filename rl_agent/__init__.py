"""rl_agent: DQN, DDPG, TRPO, PPO, the train / run nodes and the tools around them."""
import cartpole_sim  # noqa: F401  (puts the venv prefix on AMENT_PREFIX_PATH)
