"""Where the model fails: simulated against measured responses."""
