"""Record Meta-World scripted demonstrations as a LeRobot v3.0 dataset.

The scripted expert acts with Gaussian noise added to its executed actions while the clean expert
action is stored as the label (DART-style noise injection): behaviour cloning then sees states
slightly off the expert's path together with the correction, which is what makes a cloned policy
recover instead of drifting. Only successful episodes are kept; the scripted success rate per task
(successes / attempts) is reported.

Usage::

    from moira.data.metaworld_record import RecordConfig, record_metaworld
    result = record_metaworld(RecordConfig(out="data/metaworld", episodes_per_task=10))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from moira.data.lerobot import Episode, write_lerobot_v3
from moira.data.metaworld_env import ACTION_DIM, DEFAULT_MAX_STEPS, STATE_DIM, new_env, reset_to, scripted_policy
from moira.errors import InputError

STATE_NAMES = (
    ["hand_x", "hand_y", "hand_z", "gripper"] + [f"obj_{i}" for i in range(14)]
    + ["prev_hand_x", "prev_hand_y", "prev_hand_z", "prev_gripper"] + [f"prev_obj_{i}" for i in range(14)]
    + ["goal_x", "goal_y", "goal_z"]
)
ACTION_NAMES = ["dx", "dy", "dz", "grip"]


@dataclass(frozen=True)
class RecordConfig:
    """What to record."""

    # Output dataset folder (created; an existing dataset there is overwritten).
    out: str | Path
    # Env names; empty means all 50 tasks of the catalogue.
    tasks: tuple[str, ...] = ()
    # Successful episodes to keep per task.
    episodes_per_task: int = 10
    # Base seed; each task derives its own (recording and evaluation must use different seeds).
    seed: int = 0
    # Std of the Gaussian noise on executed actions (labels stay clean). 0 records plain rollouts.
    noise: float = 0.1
    # Step cap per episode; an episode that has not succeeded by then is dropped.
    max_steps: int = DEFAULT_MAX_STEPS
    # Give up on a task after this many attempts per wanted episode (weak scripted experts).
    max_attempts_factor: int = 3
    # Steps recorded after the first success (the policy also sees "done" states).
    extra_steps: int = 0
    # Instruction per task; default: the catalogue's.
    instructions: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.episodes_per_task < 1:
            raise InputError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.noise < 0:
            raise InputError(f"noise must be >= 0, got {self.noise}")
        if self.max_steps < 1:
            raise InputError(f"max_steps must be >= 1, got {self.max_steps}")


@dataclass(frozen=True)
class TaskRecordStats:
    """How recording one task went."""

    task: str
    attempts: int
    successes: int
    mean_length: float

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.attempts, 1)


def record_episode(env, policy, obs: np.ndarray, max_steps: int, noise: float, rng: np.random.Generator,
                   extra_steps: int = 0):
    """One scripted episode from ``obs`` (a freshly reset env) → (states (T, 39), clean actions (T, 4), success)."""
    states, actions = [], []
    success, after = False, 0
    for _ in range(max_steps):
        a = np.clip(policy.get_action(obs), -1.0, 1.0).astype(np.float32)
        states.append(np.asarray(obs, dtype=np.float32))
        actions.append(a)
        executed = np.clip(a + rng.normal(0.0, noise, ACTION_DIM), -1.0, 1.0) if noise > 0 else a
        obs, _, terminated, truncated, info = env.step(executed)
        if success or int(info.get("success", 0)) == 1:
            success = True
            after += 1
            if after > extra_steps:
                break
        if truncated or (terminated and not success):
            break
    return np.stack(states), np.stack(actions), success


def record_metaworld(config: RecordConfig, progress: bool = True) -> tuple[Path, list[TaskRecordStats]]:
    """Record the scripted demonstrations of ``config`` and write the dataset.

    Returns:
        (dataset folder, per-task statistics).
    """
    from moira.tasks.metaworld import task_by_id

    catalogue = task_by_id()
    tasks = list(config.tasks) or list(catalogue)
    unknown = [t for t in tasks if t not in catalogue]
    if unknown:
        from moira.errors import UnknownNameError

        raise UnknownNameError("Meta-World task", unknown[0], catalogue)
    episodes: list[Episode] = []
    stats: list[TaskRecordStats] = []
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]record[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), disable=not progress, transient=False, console=Console(stderr=True)) as bar:
        job = bar.add_task("", total=len(tasks) * config.episodes_per_task)
        for t_i, task in enumerate(tasks):
            bar.update(job, description=task)
            env = new_env(task)
            policy = scripted_policy(task)
            rng = np.random.default_rng([config.seed, t_i, 17])
            text = config.instructions.get(task, catalogue[task].instruction)
            kept, attempts, lengths = 0, 0, []
            while kept < config.episodes_per_task and attempts < config.episodes_per_task * config.max_attempts_factor:
                attempts += 1
                obs = reset_to(env, task, config.seed, attempts - 1)
                s, a, ok = record_episode(env, policy, obs, config.max_steps, config.noise, rng, config.extra_steps)
                if ok:
                    kept += 1
                    lengths.append(len(s))
                    episodes.append(Episode(text, s, a, {"env": task, "seed": config.seed, "attempt": attempts}))
                    bar.advance(job)
            env.close()
            bar.advance(job, config.episodes_per_task - kept)
            stats.append(TaskRecordStats(task, attempts, kept, float(np.mean(lengths)) if lengths else 0.0))
    root = write_lerobot_v3(
        config.out, episodes, fps=80.0, robot_type="sawyer", state_names=STATE_NAMES, action_names=ACTION_NAMES,
        extra_info={"moira": {"source": "metaworld scripted policies", "seed": config.seed, "noise": config.noise,
                              "episodes_per_task": config.episodes_per_task, "max_steps": config.max_steps,
                              "env_of_task": {catalogue[t].instruction if t not in config.instructions else config.instructions[t]: t for t in tasks}}},
    )
    return root, stats


def print_record_stats(stats: Sequence[TaskRecordStats], console=None) -> None:
    """A rich table of the scripted success rate per task."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Meta-World scripted demonstrations")
    for col in ("task", "kept", "attempts", "scripted success", "mean length"):
        table.add_column(col, justify="left" if col == "task" else "right")
    for s in stats:
        table.add_row(s.task, str(s.successes), str(s.attempts), f"{100 * s.success_rate:.0f}%", f"{s.mean_length:.0f}")
    (console or Console()).print(table)


assert len(STATE_NAMES) == STATE_DIM
