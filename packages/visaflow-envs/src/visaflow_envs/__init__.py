"""visaflow-envs."""
