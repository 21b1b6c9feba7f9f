"""bopbench.datasets."""
