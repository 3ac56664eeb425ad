"""What is due: the pure grid of slots and the gcd set of periods (no clock, no loop)."""
