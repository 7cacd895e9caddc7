"""Rebuild this example's LeRobot expert: a small ACT policy and one LoRA adapter, on the CPU, offline.

    .venv-lerobot/bin/python examples/mixed-pool/make_lerobot_expert.py

Records scripted Meta-World reach demonstrations as a LeRobot v3.0 dataset (what ``moira data record
metaworld`` writes), builds a randomly initialised ACT from its config on that dataset's state-only
features (nothing is downloaded), trains a PEFT LoRA adapter on it for a few steps, and writes
``lerobot/act-base`` (policy + processors) and ``lerobot/act-reach`` (the adapter) beside this file.
A plumbing example: an expert trained this little does not solve the task.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from moira.data.lerobot import read_lerobot
from moira.data.metaworld_record import RecordConfig, record_metaworld
from moira.testing.lerobot import tiny_act_policy, train_lora_adapter

HERE = Path(__file__).resolve().parent


def main() -> None:
    out = HERE / "lerobot"
    shutil.rmtree(out, ignore_errors=True)
    with tempfile.TemporaryDirectory() as tmp:
        ds, _ = record_metaworld(RecordConfig(out=Path(tmp) / "reach", tasks=("reach-v3",), episodes_per_task=4,
                                              max_steps=150), progress=False)
        base = tiny_act_policy(ds, out / "act-base")
        task = next(read_lerobot(ds).episodes()).task
        train_lora_adapter(base, ds, out / "act-reach", tasks=[task], steps=40)
    for junk in out.rglob("README.md"):  # PEFT's model-card stub
        junk.unlink()
    # Portable and stable: the base as a path from the repository root (LeRobot's make_policy reads it;
    # MoIRA reads the pool's policy.path), target modules sorted (PEFT writes them in hash order).
    cfg_path = out / "act-reach" / "adapter_config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["base_model_name_or_path"] = "examples/mixed-pool/lerobot/act-base"
    cfg["target_modules"] = sorted(cfg["target_modules"])
    cfg_path.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    policy_cfg = out / "act-reach" / "config.json"
    policy_cfg.write_text(policy_cfg.read_text().replace(str(out / "act-base"), cfg["base_model_name_or_path"]))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
