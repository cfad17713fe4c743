"""CALVIN-style playtable in pybullet: scenes A-D, the 34 tasks, instructions and symbolic states."""

from .env import PlaytableEnv, SimulationError

__all__ = ["PlaytableEnv", "SimulationError"]
