"""bopbench.pipelines.presets."""
