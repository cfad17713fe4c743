"""An example third-party visaflow tracker plugin (see README.md, "Writing a tracker plugin")."""
