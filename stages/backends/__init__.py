"""bopbench.stages.backends."""
