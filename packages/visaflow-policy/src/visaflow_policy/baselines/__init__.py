"""Baseline policies of the paper's real-world experiment, registered as plugins like a third party's would be:
`gr-mg` (GR-MG-style: no flow, a goal-image token) and `diffusion` (Diffusion Policy, Chi et al. 2023)."""
