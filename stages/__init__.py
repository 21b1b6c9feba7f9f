"""bopbench.stages."""
