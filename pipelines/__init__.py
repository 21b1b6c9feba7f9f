"""bopbench.pipelines."""
