"""visaflow-ground."""
