"""hw_bridge (quanser-im)."""
