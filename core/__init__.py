"""bopbench.core."""
