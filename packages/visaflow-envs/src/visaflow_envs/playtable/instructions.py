"""The playtable's language is CALVIN's: the tables and the lookup live in visaflow_core.datasets.calvin_tasks."""

from visaflow_core.datasets.calvin_tasks import (
    COLORS,
    EARLIER_VALIDATION_INSTRUCTION,
    TRAIN_INSTRUCTIONS,
    VALIDATION_INSTRUCTION,
    task_for_instruction,
)

__all__ = ["COLORS", "EARLIER_VALIDATION_INSTRUCTION", "TRAIN_INSTRUCTIONS", "VALIDATION_INSTRUCTION",
           "task_for_instruction"]
