"""intrinsic_reward: Prediction Error and Surprisal (thesis chapter 4), in-process and as a node."""
import cartpole_sim  # noqa: F401  (puts the venv prefix on AMENT_PREFIX_PATH)
