"""Algorithm name → class: the one list of algorithms (configs, nodes and grids read it)."""
from rl_agent.algorithms.ddpg import DDPG
from rl_agent.algorithms.dqn import DQN
from rl_agent.algorithms.on_policy import OnPolicyAgent
from rl_agent.algorithms.ppo import PPO
from rl_agent.algorithms.trpo import TRPO

ALGORITHM_CLASSES = {"trpo": TRPO, "ppo": PPO, "dqn": DQN, "ddpg": DDPG}
ON_POLICY = tuple(name for name, cls in ALGORITHM_CLASSES.items()
                  if issubclass(cls, OnPolicyAgent))
OFF_POLICY = tuple(name for name in ALGORITHM_CLASSES if name not in ON_POLICY)
