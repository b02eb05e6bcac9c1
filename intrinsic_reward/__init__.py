"""intrinsic_reward: Prediction Error and Surprisal (thesis chapter 4), in-process and as a node."""
