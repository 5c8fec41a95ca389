"""The task catalogue: procedural plug/socket pairs and the AutoMate assemblies, by task id."""

from srsa_jax.tasks.base import Task
from srsa_jax.tasks.pointcloud import sample_point_clouds
from srsa_jax.tasks.procedural import EASY_TASK_ID, SMOKE_TASK_IDS
from srsa_jax.tasks.registry import get_task, list_task_ids, task_set

__all__ = [
    "EASY_TASK_ID",
    "SMOKE_TASK_IDS",
    "Task",
    "get_task",
    "list_task_ids",
    "sample_point_clouds",
    "task_set",
]
