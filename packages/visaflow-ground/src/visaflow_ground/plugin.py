"""Built-in visaflow-ground plugins, registered through visaflow's hooks (filled in by the ground issue)."""
