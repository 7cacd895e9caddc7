"""Fixtures of the LeRobot tests: a Meta-World LeRobot dataset, a tiny ACT policy, two LoRA adapters.

Everything is built here on the CPU (nothing is downloaded), once per session.
"""

from __future__ import annotations

import pytest
import torch

from moira.testing.lerobot import METAWORLD_INPUTS

# These policies are tiny: one thread runs them fastest, and several threads on a shared 2-core
# machine spin against each other (a diffusion step took 100x longer with 2 threads under load).
torch.set_num_threads(1)

TASKS = ("push-v3", "reach-v3")


@pytest.fixture(scope="session")
def lerobot_experts(tmp_path_factory):
    """(dataset, base policy folder, {task: adapter folder}, {task: instruction})."""
    from moira.data.lerobot import read_lerobot
    from moira.data.metaworld_record import RecordConfig, record_metaworld
    from moira.testing.lerobot import tiny_act_policy, train_lora_adapter

    root = tmp_path_factory.mktemp("lerobot")
    ds, _ = record_metaworld(RecordConfig(out=root / "data", tasks=TASKS, episodes_per_task=2, max_steps=150), progress=False)
    instructions = sorted({e.task for e in read_lerobot(ds).episodes()})
    by_task = {t: next(i for i in instructions if t.split("-")[0] in i) for t in TASKS}
    base = tiny_act_policy(ds, root / "act-base")
    adapters = {t: train_lora_adapter(base, ds, root / f"act-{t}", tasks=[by_task[t]], steps=10, seed=k)
                for k, t in enumerate(TASKS)}
    return ds, base, adapters, by_task


@pytest.fixture(scope="session")
def inputs():
    return dict(METAWORLD_INPUTS)


@pytest.fixture(scope="session")
def diffusion_experts(lerobot_experts, tmp_path_factory):
    """(base diffusion policy folder, {task: adapter folder}) on the same dataset."""
    from moira.testing.lerobot import tiny_diffusion_policy, train_lora_adapter

    ds, _, _, by_task = lerobot_experts
    root = tmp_path_factory.mktemp("diffusion")
    base = tiny_diffusion_policy(ds, root / "base")
    adapters = {t: train_lora_adapter(base, ds, root / f"dp-{t}", tasks=[by_task[t]], steps=3, seed=k)
                for k, t in enumerate(TASKS)}
    return base, adapters
