"""hw_bridge: the real Quanser cart-pole behind the plant contract (DESIGN §9)."""
