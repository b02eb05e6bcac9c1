"""rl_agent (quanser-im)."""
