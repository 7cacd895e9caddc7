"""Wall time of `moira route` in a fresh process against `python -c "import torch"`, in alternating rounds.

Each round runs every command once, in the same order, so a change of machine load touches all of
them alike; one untimed round first warms the caches (the ONNX export, the description
embeddings). Medians and every round go to the JSON file named by --out, with the git revision and
the load average:

    python scripts/cli_startup.py --rounds 10 --out docs/results/cli-startup.json
    python scripts/cli_startup.py --before /path/to/old/checkout/.venv/bin/moira ...   # add an older `moira`
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MOIRA = [sys.executable, "-m", "moira.cli.main"]
COMMANDS = {
    "route metaworld (MiniLM default)": [*MOIRA, "route", "--pool", "metaworld", "open the drawer"],
    "route libero-spatial-goal (cascade; MiniLM decides)": [*MOIRA, "route", "--pool", "libero-spatial-goal",
                                                            "put the black bowl on the plate"],
    "python -c 'import torch'": [sys.executable, "-c", "import torch"],
}


def _run(cmd: list[str], env: dict[str, str] | None = None) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT, env=env)
    return time.perf_counter() - t0


def _rev(folder: Path) -> str:
    return subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--before", help="an older `moira` console script, timed on the metaworld route too")
    args = ap.parse_args()
    commands = dict(COMMANDS)
    envs: dict[str, dict[str, str] | None] = {k: None for k in commands}
    before_rev = None
    if args.before:
        # The older checkout's own code: not this tree's, whatever PYTHONPATH says.
        name = "route metaworld, before (--before)"
        commands[name] = [args.before, "route", "--pool", "metaworld", "open the drawer"]
        envs[name] = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        before_rev = _rev(Path(args.before).resolve().parents[2])
    for name, cmd in commands.items():  # warm-up: caches built, files in the page cache
        _run(cmd, envs[name])
    rounds: dict[str, list[float]] = {k: [] for k in commands}
    load = [os.getloadavg()[0]]
    for _ in range(args.rounds):
        for name, cmd in commands.items():
            rounds[name].append(round(_run(cmd, envs[name]), 3))
        load.append(os.getloadavg()[0])
    res = {"git": _rev(ROOT), "before_git": before_rev, "rounds": args.rounds,
           "load_average_1min": [round(x, 2) for x in load],
           "median_s": {k: round(statistics.median(v), 2) for k, v in rounds.items()}, "runs_s": rounds,
           "env": {k: os.environ.get(k) for k in ("MOIRA_NUM_THREADS", "MOIRA_CACHE_DIR")}}
    text = json.dumps(res, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
