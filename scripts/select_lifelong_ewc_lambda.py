"""Choose EWC's lambda for `moira bench lifelong` on data the benchmark never uses.

Training seed 0 (the benchmark's seeds are 1-3), its own recorded demonstrations, two stages
(articulate, then press) of the standard profile's recipe. For each lambda of the grid the EWC
learner's open-loop chunk MSE on both families' demonstrations after stage 2 is measured; the
criterion, fixed before any run: the smallest mean of the two MSEs (stability and plasticity
weighted equally); a tie goes to the larger lambda. No closed-loop rollout is involved.

    MOIRA_NUM_THREADS=1 python scripts/select_lifelong_ewc_lambda.py docs/lifelong/ewc-lambda.json
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

GRID = (0.0, 5e1, 5e2, 5e3, 5e4, 5e5)


def main(out: str) -> None:
    from moira.benchmarks.lifelong import get_profile, stage_tasks
    from moira.data.metaworld_record import RecordConfig, record_metaworld
    from moira.encoders import default_encoder
    from moira.policies.metaworld_mlp import TextCache
    from moira.provenance import git_revision
    from moira.train.lifelong import Learner, pretrain_backbone
    from moira.train.metaworld import demos_by_task, make_samples

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    prof = get_profile("standard")
    fams = ("articulate", "press")
    tasks = stage_tasks(fams, prof.tasks_per_family)
    tmp = Path(tempfile.mkdtemp(prefix="ewc-lambda-"))
    data, _ = record_metaworld(RecordConfig(out=tmp / "data", tasks=tuple(t for f in fams for t in tasks[f]),
                                            episodes_per_task=prof.demos, seed=0), progress=False)
    demos = demos_by_task(data)
    text = TextCache(default_encoder())
    eps = {f: [e for t in tasks[f] for e in demos[t]] for f in fams}
    samples = {f: make_samples(eps[f], prof.train.model.horizon, text) for f in fams}
    backbone = pretrain_backbone(eps["articulate"], prof.train, text, 0)

    def mse(model, s):
        with torch.no_grad():
            return float(torch.mean((model(state=s.states, text=s.texts[s.text_rows]) - s.targets) ** 2))

    rows = []
    for lam in GRID:
        cfg = replace(prof.train, ewc_lambda=lam)
        lr = Learner.fresh(backbone, cfg, 1)
        dirs = [tmp / f"l{lam}" / f"a{e}" for e in range(cfg.checkpoints)]
        lr.train_stage(samples["articulate"], cfg, 2, dirs)
        lr.end_stage_ewc(samples["articulate"], cfg, 3)
        lr.train_stage(samples["press"], cfg, 4, [d.with_name("b" + d.name[1:]) for d in dirs], ewc=True)
        a, b = mse(lr.model, samples["articulate"]), mse(lr.model, samples["press"])
        rows.append({"lambda": lam, "mse_first_family": a, "mse_second_family": b, "criterion": (a + b) / 2})
        print(rows[-1], flush=True)
    best = min(rows, key=lambda r: (round(r["criterion"], 6), -r["lambda"]))
    Path(out).write_text(json.dumps({"git_revision": git_revision(), "seed": 0, "families": fams, "tasks": tasks,
                                     "criterion": "mean open-loop chunk MSE on both families' demonstrations after stage 2",
                                     "rows": rows, "chosen": best["lambda"], "wall_s": time.perf_counter() - t0},
                                    indent=2))
    print("chosen lambda", best["lambda"])


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/lifelong/ewc-lambda.json")
