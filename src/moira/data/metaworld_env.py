"""Meta-World environments as MoIRA uses them: one construction for recording and evaluation.

Meta-World v3 is fully observable here: the 39-D observation ends with the 3-D goal position
(hand 0:3, gripper 3, objects 4:18, the previous frame's 18 values 18:36, goal 36:39), so a state
policy sees where to go. (``gymnasium.make("Meta-World/MT1", env_name=..., seed=...)`` gives the
same observation; it draws one of the seed's 50 configurations per reset.)

Building ``Meta-World/MT1`` is expensive (it resets a scratch environment 50 times to draw its goal
configurations), so we draw each task's 50 configurations once per seed (``task_configs``) and
reset cheap environment instances to configuration ``k`` for episode ``k``: every method then sees
exactly the same episodes. Recording and evaluation use different seeds, so evaluated
configurations were never demonstrated.
"""

from __future__ import annotations

import warnings
import zlib
from functools import lru_cache
from typing import Any

import numpy as np

from moira.errors import InputError, UnknownNameError, require_package

STATE_DIM = 39
ACTION_DIM = 4
# Scripted experts solve every task within ~280 steps here (median ~75); 500 is Meta-World's cap.
DEFAULT_MAX_STEPS = 300
# Configurations Meta-World draws per task and seed.
N_CONFIGS = 50


def task_seed(base: int, task: str) -> int:
    """A per-task seed derived from ``base`` (stable across processes, unlike ``hash``)."""
    return (base * 1_000_003 + zlib.crc32(task.encode())) % (2**31)


def _check(task: str) -> None:
    require_package("metaworld", "metaworld==3.1.1", "Meta-World simulation")
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise UnknownNameError("Meta-World task", task, ENV_POLICY_MAP)
    warnings.filterwarnings("ignore", module=r"gymnasium\..*")
    warnings.filterwarnings("ignore", module=r"metaworld\..*")


@lru_cache(maxsize=256)
def task_configs(task: str, seed: int) -> tuple[Any, ...]:
    """The 50 goal/object configurations of ``task`` for ``seed`` (Meta-World ``Task`` records).

    Drawing them costs 50 scratch resets, so they are cached on disk (JSON; the records' payload
    is Meta-World's own serialisation, base64-encoded as in its checkpoint wrapper).
    """
    import base64
    import json

    from moira.assets import cache_dir

    _check(task)
    import metaworld
    from metaworld.types import Task

    from importlib.metadata import version

    path = cache_dir("metaworld-configs") / f"metaworld-{version('metaworld')}-{task}-{seed}.json"
    if path.is_file():
        try:
            rows = json.loads(path.read_text())
            return tuple(Task(env_name=r["env_name"], data=base64.b64decode(r["data"])) for r in rows)
        except (OSError, ValueError, KeyError):
            pass  # a torn or foreign file: draw again
    tasks = tuple(metaworld.MT1(task, seed=task_seed(seed, task)).train_tasks)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps([{"env_name": t.env_name, "data": base64.b64encode(t.data).decode("ascii")} for t in tasks]))
    tmp.replace(path)
    return tasks


def new_env(task: str) -> Any:
    """A bare Meta-World v3 environment of ``task`` (call ``reset_to`` before stepping)."""
    _check(task)
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return ALL_V3_ENVIRONMENTS[task]()


def block_seed(seed: int, block: int) -> int:
    """The seed of configuration block ``block`` (episodes ``50 * block ..``) under ``seed``.

    Block 0 is ``seed`` itself (episodes 0-49 are what they always were); later blocks draw fresh
    configurations from seeds far from any recording or evaluation seed a user would pick.
    """
    return seed if block == 0 else 2**30 + (seed * 10_007 + block) % 2**29


def reset_to(env: Any, task: str, seed: int, episode: int) -> np.ndarray:
    """Reset ``env`` to start state ``episode`` of ``task`` under ``seed``; returns the observation.

    Meta-World draws 50 configurations per seed, so episode ``k`` is configuration ``k % 50`` of
    block ``k // 50`` (``block_seed``): more than 50 episodes get more than 50 distinct start states.
    """
    if episode < 0:
        raise InputError(f"episode must be >= 0, got {episode}")
    env.set_task(task_configs(task, block_seed(seed, episode // N_CONFIGS))[episode % N_CONFIGS])
    obs, _ = env.reset()
    return np.asarray(obs, dtype=np.float32)


class EnvPool:
    """Reusable environment instances per task (creating one costs far more than resetting it)."""

    def __init__(self) -> None:
        self._free: dict[str, list[Any]] = {}

    def take(self, task: str) -> Any:
        free = self._free.setdefault(task, [])
        return free.pop() if free else new_env(task)

    def give(self, task: str, env: Any) -> None:
        self._free.setdefault(task, []).append(env)

    def close(self) -> None:
        for envs in self._free.values():
            for e in envs:
                e.close()
        self._free.clear()


def scripted_policy(task: str) -> Any:
    """Meta-World's scripted expert for ``task`` (``get_action(obs) -> (4,)``)."""
    _check(task)
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()
