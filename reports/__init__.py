"""bopbench.reports."""
