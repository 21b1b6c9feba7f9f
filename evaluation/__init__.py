"""bopbench.evaluation."""
