"""visaflow-track."""
