"""intrinsic_reward (quanser-im)."""
