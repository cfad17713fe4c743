"""Built-in visaflow-track plugins, registered through visaflow's hooks (filled in by the track issue)."""
