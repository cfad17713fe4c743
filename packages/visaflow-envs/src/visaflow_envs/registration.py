"""The gymnasium ids of visaflow's envs, registered when `visaflow_envs` is imported.

gymnasium >= 1.0 no longer loads third-party envs from entry points (its plugin system was removed),
so the ids exist once this package is imported: ``import visaflow_envs`` then
``gymnasium.make("visaflow/Playtable-v0", scene="D")``, or in one string
``gymnasium.make("visaflow_envs:visaflow/Playtable-v0")``. Registering imports no simulator: the entry
points are strings that gymnasium resolves in ``make``.
"""

from __future__ import annotations

#: steps after which gymnasium's TimeLimit truncates an episode (CALVIN's EP_LEN, 360 at 30 Hz)
EPISODE_STEPS = 360

GYMNASIUM_ENVS = {
    "visaflow/Playtable-v0": "visaflow_envs.playtable.env:PlaytableEnv",
    "visaflow/Franka-v0": "visaflow_envs.franka.env:FrankaEnv",
}


def register_gymnasium_envs() -> None:
    """Register GYMNASIUM_ENVS with gymnasium (ids already registered are left as they are)."""
    import gymnasium

    for env_id, entry_point in GYMNASIUM_ENVS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry_point, max_episode_steps=EPISODE_STEPS)
