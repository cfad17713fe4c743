"""Built-in visaflow-policy plugins, registered through visaflow's hooks (filled in by the policy issue)."""
