"""The four algorithms (thesis chapter 3) and their parts, no ROS: the on- and off-policy
bases, TRPO, PPO, DQN, DDPG, rollouts, advantages, the replay buffer, exploration noise,
networks; ``registry`` maps names to classes."""
