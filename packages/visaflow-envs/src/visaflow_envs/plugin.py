"""Built-in envs and the scripted expert policy, registered through visaflow's hooks.

Factories import their modules lazily so that listing plugins never loads a simulator.
"""

from __future__ import annotations

from visaflow_core import hookimpl


def _playtable(**options):
    from visaflow_envs.playtable import PlaytableEnv

    return PlaytableEnv(**options)


def _franka(**options):
    from visaflow_envs.franka import FrankaEnv

    return FrankaEnv(**options)


def _calvin(**options):
    from visaflow_envs.calvin.real_env import CalvinEnv

    return CalvinEnv(**options)


def _expert(**options):
    """The scripted expert of the env passed as `env`: its `scripted_expert(**options)` (the playtable's
    expert for an env without one, e.g. CALVIN's own, whose tasks it shares, or with no env)."""
    factory = getattr(options.get("env"), "scripted_expert", None)
    if factory is None:
        from visaflow_envs.playtable.expert import ExpertPolicy

        factory = ExpertPolicy
    return factory(**options)


def _franka_expert(**options):
    from visaflow_envs.franka.expert import FrankaExpert

    return FrankaExpert(**options)


@hookimpl
def register_envs(register):
    register("playtable", _playtable)
    register("franka", _franka)
    register("calvin", _calvin)


@hookimpl
def register_policies(register):
    register("expert", _expert)
    register("franka-expert", _franka_expert)
