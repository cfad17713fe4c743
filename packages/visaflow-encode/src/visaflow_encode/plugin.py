"""Built-in visaflow-encode plugins, registered through visaflow's hooks (filled in by the encode issue)."""
