"""Algorithm name → class (the one place the train node looks them up)."""
from rl_agent.ddpg import DDPG
from rl_agent.dqn import DQN
from rl_agent.ppo import PPO
from rl_agent.trpo import TRPO

ALGORITHM_CLASSES = {"trpo": TRPO, "ppo": PPO, "dqn": DQN, "ddpg": DDPG}
