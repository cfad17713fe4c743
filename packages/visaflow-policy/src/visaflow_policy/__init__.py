"""visaflow-policy."""
