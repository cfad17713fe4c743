"""visaflow-envs: importing it registers the gymnasium ids visaflow/Playtable-v0 and visaflow/Franka-v0."""

from visaflow_envs.registration import register_gymnasium_envs

register_gymnasium_envs()
