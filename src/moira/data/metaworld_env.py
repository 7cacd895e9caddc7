"""Meta-World environments as MoIRA uses them: one construction for recording and evaluation.

``gymnasium.make("Meta-World/MT1", env_name=..., seed=...)`` is fully observable in v3: the 39-D
observation ends with the 3-D goal position (hand 0:3, gripper 3, objects 4:18, the previous
frame's 18 values 18:36, goal 36:39), so a state policy sees where to go. Each reset draws one of
the seed's 50 goal/object configurations; recording and evaluation use different seeds so the
evaluated configurations were never demonstrated.
"""

from __future__ import annotations

import warnings
import zlib
from typing import Any

from moira.errors import InputError, require_package

STATE_DIM = 39
ACTION_DIM = 4
# Scripted experts solve every task within ~280 steps here (median ~75); 500 is Meta-World's cap.
DEFAULT_MAX_STEPS = 300


def task_seed(base: int, task: str) -> int:
    """A per-task seed derived from ``base`` (stable across processes, unlike ``hash``)."""
    return (base * 1_000_003 + zlib.crc32(task.encode())) % (2**31)


def make_env(task: str, seed: int) -> Any:
    """One Meta-World v3 environment (gymnasium), seeded; warnings about obs bounds silenced."""
    require_package("metaworld", "metaworld==3.1.1", "Meta-World simulation")
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/ namespace)
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        from moira.errors import UnknownNameError

        raise UnknownNameError("Meta-World task", task, ENV_POLICY_MAP)
    warnings.filterwarnings("ignore", module=r"gymnasium\..*")
    warnings.filterwarnings("ignore", module=r"metaworld\..*")
    return gym.make("Meta-World/MT1", env_name=task, seed=task_seed(seed, task))


def scripted_policy(task: str) -> Any:
    """Meta-World's scripted expert for ``task`` (``get_action(obs) -> (4,)``)."""
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise InputError(f"no scripted policy for {task!r}")
    return ENV_POLICY_MAP[task]()
