"""visaflow-encode."""
