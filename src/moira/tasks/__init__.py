"""Task catalogues (LIBERO, GR1, Meta-World) and task sets: which instructions to route, and which
expert should get each.

Usage::

    from moira.tasks import load_task_set, catalog
    items = load_task_set("libero", load_pool("libero-spatial-goal"), perturbed=True)
"""

from moira.tasks.catalog import STYLES, TaskInfo, TaskItem, catalog, catalog_names, find_task, register_catalog
from moira.tasks.files import load_jsonl_tasks, load_lerobot_tasks, read_lerobot_tasks
from moira.tasks.registry import LANGUAGES, default_task_set, load_task_set, task_set_names

__all__ = [
    "LANGUAGES",
    "STYLES",
    "TaskInfo",
    "TaskItem",
    "catalog",
    "catalog_names",
    "default_task_set",
    "find_task",
    "load_jsonl_tasks",
    "load_lerobot_tasks",
    "load_task_set",
    "read_lerobot_tasks",
    "register_catalog",
    "task_set_names",
]
