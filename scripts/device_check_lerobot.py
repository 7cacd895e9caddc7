"""LeRobot experts on a GPU (issue 11's device check): regimes vs LeRobot's own PeftModel inference.

    python scripts/device_check_lerobot.py RESULT.json [--device cuda] [--dim-model 512]

Builds, offline, a LeRobot v3.0 dataset of synthetic state-only episodes, an ACT policy from its
config (dim_model 512 by default: ACT's own width) and three PEFT LoRA adapters trained for a few steps;
then, per serving regime, checks a mixed batch of 8 rows against LeRobot's PeftModel inference of each
row's adapter on the same device, and times a mixed batch, a one-expert batch and an expert switch.
Prints a summary; writes the numbers to RESULT.json. Exit 1 when an output differs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _dataset(root: Path, tasks: list[str], seed: int = 0) -> Path:
    from moira.data.lerobot import Episode, write_lerobot_v3

    rng = np.random.default_rng(seed)
    eps = []
    for k, t in enumerate(tasks):
        for _ in range(3):
            s = rng.normal(size=(40, 39)).astype(np.float32)
            a = np.tanh(s[:, :4] + k).astype(np.float32)  # a different mapping per task
            eps.append(Episode(task=t, states=s, actions=a))
    return write_lerobot_v3(root, eps)


def _ms(fn, n: int, device: str) -> float:
    times = []
    for _ in range(n):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("result")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dim-model", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    # Exact float32 matmuls on both sides, so equality is a statement about the adapters, not TF32.
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False

    from peft import PeftModel

    from moira.engine.lerobot_backend import lerobot_backend
    from moira.policies.lerobot import import_lerobot
    from moira.serving import regime_names
    from moira.testing.lerobot import METAWORLD_INPUTS, tiny_act_policy, train_lora_adapter

    lerobot = import_lerobot()
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    dev = args.device
    report: dict = {"device": dev, "torch": torch.__version__, "lerobot": lerobot.__version__,
                    "gpu": torch.cuda.get_device_name(0) if dev.startswith("cuda") else None,
                    "dim_model": args.dim_model, "regimes": {}}
    tasks = ["push the puck to the goal", "reach the goal position", "open the drawer"]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ds = _dataset(Path(tmp) / "data", tasks)
        base = tiny_act_policy(ds, Path(tmp) / "base", dim_model=args.dim_model)
        adapters = {f"e{k}": train_lora_adapter(base, ds, Path(tmp) / f"a{k}", tasks=[t], steps=5, rank=16, seed=k)
                    for k, t in enumerate(tasks)}
        report["build_s"] = time.perf_counter() - t0
        ids = ["e0", "e1", "e2", "e0", "e1", "e2", "e0", "e0"]
        rng = np.random.default_rng(1)
        obs = [{"observation/state": rng.normal(size=39).astype(np.float32), "prompt": tasks[int(e[1])]} for e in ids]
        # LeRobot's own inference, one PeftModel per adapter, on the same device.
        refs = {}
        for e, folder in adapters.items():
            policy = PeftModel.from_pretrained(ACTPolicy.from_pretrained(str(base)), str(folder)).to(dev).eval()
            pre, post = make_pre_post_processors(policy.config, pretrained_path=str(base),
                                                 preprocessor_overrides={"device_processor": {"device": dev}})
            rows = [i for i, x in enumerate(ids) if x == e]
            x = torch.from_numpy(np.stack([obs[i]["observation/state"] for i in rows]))
            batch = pre({"observation.state": x, "observation.environment_state": x, "task": [obs[i]["prompt"] for i in rows]})
            with torch.inference_mode():
                out = post(policy.predict_action_chunk(batch)).cpu().numpy()
            refs.update({i: out[j] for j, i in enumerate(rows)})
        ref = np.stack([refs[i] for i in range(len(ids))])
        ok = True
        for name in regime_names():
            be = lerobot_backend(base, adapters, regime=name, device=dev, inputs=METAWORLD_INPUTS)
            got = be.infer_batch(obs, ids)
            err = float(np.abs(got - ref).max())
            ok &= err < 1e-4
            order = ["e0", "e1", "e2"]
            k = iter(range(10**9))
            row = {
                "max_abs_diff_vs_peft": err,
                "mixed_batch8_ms": _ms(lambda: be.infer_batch(obs, ids), args.repeats, dev),
                "one_expert_batch8_ms": _ms(lambda: be.infer_batch(obs, ["e0"] * 8), args.repeats, dev),
                "switch_ms": _ms(lambda: be.prepare(order[next(k) % 3]), args.repeats, dev),
            }
            report["regimes"][name] = row
            be.close()
            print(f"{name:11s} max|diff| {err:.2e}  mixed-8 {row['mixed_batch8_ms']:.2f} ms  one-expert-8 "
                  f"{row['one_expert_batch8_ms']:.2f} ms  switch {row['switch_ms']:.3f} ms", file=sys.stderr)
    report["ok"] = bool(ok)
    Path(args.result).write_text(json.dumps(report, indent=2))
    print(f"device_check_lerobot: {'OK' if ok else 'MISMATCH'} on {dev} ({report['gpu'] or 'no GPU'})", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
