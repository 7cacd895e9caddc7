"""The shipped example pool (examples/mixed-pool): a local adapter, a LeRobot policy with an adapter
and a remote expert (a real ``moira serve`` on loopback), routed and run in Meta-World."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from moira.engine import Engine, backend_for_pool
from moira.experts.pool import ExpertPool
from moira.routers import make_router
from moira.testing.processes import moira_serve

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "mixed-pool"


def test_example_mixed_pool_runs_in_metaworld(monkeypatch):
    from moira.data.metaworld_env import new_env, reset_to
    from moira.policies.lerobot import LeRobotPolicy

    monkeypatch.setenv("MOIRA_REMOTE_TOKEN", "s3cret")
    with moira_serve("--pool", "metaworld", "--token", "s3cret") as (_, port):
        data = yaml.safe_load((EXAMPLE / "pool.yaml").read_text())
        for e in data["experts"]:
            if (e.get("policy") or {}).get("kind") == "remote":
                e["policy"]["url"] = f"ws://127.0.0.1:{port}"  # the test's own server
        pool = ExpertPool.from_dict(data, root=EXAMPLE, source=str(EXAMPLE / "pool.yaml"))
        engine = Engine(make_router(None, pool), backend_for_pool(pool, regime="multi-lora", bare_expert=None),
                        replan_every=2)
        episodes = {"drawer-open-v3": ("pull the drawer open", "mw_articulate"),
                    "reach-v3": ("reach the goal position with the gripper", "act_reach"),
                    "push-v3": ("push the puck to the goal", "remote_push")}
        envs, obs = {}, {}
        for task, (text, expert) in episodes.items():
            assert engine.start(text, episode_id=task).expert_id == expert
            envs[task] = new_env(task)
            obs[task] = reset_to(envs[task], task, seed=3, episode=0)
        reach = LeRobotPolicy(EXAMPLE / "lerobot/act-base", EXAMPLE / "lerobot/act-reach",
                              inputs={"observation.environment_state": "observation/state"})
        for step in range(8):
            out = engine.step({t: {"observation/state": obs[t]} for t in episodes})
            for t, (_, expert) in episodes.items():
                assert out[t].expert == expert and out[t].chunk.shape == (4, 4)
                assert np.isfinite(out[t].action).all()
            if out["reach-v3"].queried:  # the LeRobot expert's chunk is LeRobot's own (PeftModel) inference
                want = reach.infer({"observation/state": obs["reach-v3"], "prompt": episodes["reach-v3"][0]})["actions"]
                np.testing.assert_allclose(out["reach-v3"].chunk, want, atol=1e-5)
            for t in episodes:
                obs[t], *_ = envs[t].step(np.clip(out[t].action, -1, 1))
        for t in episodes:
            assert engine.end(t).steps == 8
            envs[t].close()
