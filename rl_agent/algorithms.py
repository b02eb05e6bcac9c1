"""Algorithm name → class (the one place the train node looks them up)."""
from rl_agent.ppo import PPO
from rl_agent.trpo import TRPO

ALGORITHM_CLASSES = {"trpo": TRPO, "ppo": PPO}
