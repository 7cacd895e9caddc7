"""`moira serve` with the shipped Meta-World pool, for real: ≥ 16 simultaneous websocket episodes on
different experts (through `moira bench server --json`, which checks every reply against its own
expert's directly computed action), and a bad adapter file refused at start-up with one error line."""

import json
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration


def test_sixteen_concurrent_episodes_on_different_experts_get_their_own_actions_in_mixed_batches():
    cmd = [sys.executable, "-m", "moira.cli.main", "bench", "server", "--clients", "16", "--steps", "8",
           "--episodes", "2", "--rounds", "1", "--batch-window-ms", "20", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**__import__("os").environ,
                                                                              "MOIRA_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)
    (row,) = res["rows"]
    assert row["clients"] == 16 and row["server"]["replies"] == 16 * 2 * 8
    assert row["cross_talk"] == 0 and row["errors"] == 0  # every action is its own expert's, computed directly
    assert row["server"]["mean_batch_size"] > 1  # robots on different experts really shared batches
    # 32 episode starts, each either routed or answered from the server's route cache
    assert row["server"]["route_cache_hits"] + row["server"]["route_cache_misses"] == 16 * 2
    assert row["server"]["route_cache_misses"] >= 16
    assert res["summary"]["server_alive"] and res["targets"]["cross_talk"]["met"]
    assert "experts mw_articulate, mw_press, mw_grasp, mw_push" in res["server_banner"][1]


def test_a_bad_adapter_file_is_refused_at_start_up_with_one_error_line(tmp_path):
    from moira.experts import load_pool

    src = load_pool("metaworld").root
    dst = tmp_path / "pool"
    shutil.copytree(src, dst)
    weights = next((dst / "adapters").rglob("adapter_model.safetensors"))
    weights.write_bytes(b"\0" * 64)  # truncated: not a safetensors file, and not the manifest's checksum
    r = subprocess.run([sys.executable, "-m", "moira.cli.main", "serve", "--pool", str(dst / "pool.yaml"), "--port", "0"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert "listening" not in r.stdout


def test_an_adapter_file_that_goes_bad_while_serving_fails_only_its_experts_robots(tmp_path):
    import numpy as np

    from moira.server.process import ServerProcess
    from moira.client import ServerError, WebsocketClient
    from moira.experts import load_pool

    dst = tmp_path / "pool"
    shutil.copytree(load_pool("metaworld").root, dst)
    state = np.zeros(39, np.float32)
    # disk-swap reads an adapter's file when it is first activated (and again after LRU eviction)
    with ServerProcess(["--pool", str(dst / "pool.yaml"), "--regime", "disk-swap"]) as srv:
        push = WebsocketClient("127.0.0.1", srv.port)
        assert push.infer({"observation/state": state, "prompt": "push the puck to the goal"})["expert"] == "mw_push"
        (dst / "adapters" / "mw_press" / "adapter_model.safetensors").write_bytes(b"\0" * 64)
        press = WebsocketClient("127.0.0.1", srv.port)
        with pytest.raises(ServerError, match=r"^AdapterError: .*mw_press"):
            press.infer({"observation/state": state, "prompt": "press the button on the front of the box"})
        # every other robot keeps being served, and so does a new one on a good expert
        for _ in range(3):
            assert push.infer({"observation/state": state})["expert"] == "mw_push"
        door = WebsocketClient("127.0.0.1", srv.port)
        assert door.infer({"observation/state": state, "prompt": "open the door by pulling its handle"})["expert"] == "mw_articulate"
        assert srv.alive


def test_a_pool_that_cannot_abstain_is_said_at_start_up_and_on_healthz(tmp_path):
    import httpx
    import yaml

    from moira.experts import load_pool
    from moira.server.process import ServerProcess

    src = load_pool("metaworld").root
    dst = tmp_path / "pool"
    shutil.copytree(src, dst)
    manifest = yaml.safe_load((dst / "pool.yaml").read_text())
    manifest["calibration"] = []  # as a user's own pool before `moira calibrate`
    (dst / "pool.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    with ServerProcess(["--pool", str(dst / "pool.yaml")]) as srv:
        health = httpx.get(f"http://127.0.0.1:{srv.port}/healthz", timeout=10).json()
        assert "no calibration" in (health["calibration_warning"] or "")
    assert "warning: pool 'metaworld' has no calibration" in srv.output
    assert "moira calibrate --pool" in srv.output


def test_sighup_reloads_the_pool_of_a_running_server(tmp_path):
    import os
    import signal
    import time

    import httpx
    import numpy as np
    import yaml

    from moira.client import WebsocketClient
    from moira.experts import load_pool
    from moira.server.process import ServerProcess

    src = load_pool("metaworld").root
    dst = tmp_path / "pool"
    shutil.copytree(src, dst)
    path = dst / "pool.yaml"
    with ServerProcess(["--pool", str(path)]) as srv:
        with WebsocketClient("127.0.0.1", srv.port, timeout=60) as robot:
            first = robot.infer({"observation/state": np.zeros(39, np.float32),
                                 "prompt": "open the door by pulling its handle"})
            manifest = yaml.safe_load(path.read_text())
            push = next(e for e in manifest["experts"] if e["id"] == "mw_push")
            manifest["experts"].insert(0, {**push, "id": "mw_sweep", "name": "Sweeper",
                                           "examples": [{"instruction": "sweep the crumbs off the table", "task": "sweep"}],
                                           "tasks": ["sweep"], "held_out_tasks": []})
            path.write_text(yaml.safe_dump(manifest, sort_keys=False))
            os.kill(srv.proc.pid, signal.SIGHUP)
            deadline = time.monotonic() + 60
            while "pool reloaded" not in srv.output and time.monotonic() < deadline:
                time.sleep(0.1)
            again = robot.infer({"observation/state": np.zeros(39, np.float32)})  # the live episode goes on
        health = httpx.get(f"http://127.0.0.1:{srv.port}/healthz", timeout=10).json()
        with WebsocketClient("127.0.0.1", srv.port, timeout=60) as newcomer:
            assert "mw_sweep" in newcomer.metadata["experts"]
            out = newcomer.infer({"observation/state": np.zeros(39, np.float32),
                                  "prompt": "sweep the crumbs off the table"})
    assert "pool reloaded (version 2; added ['mw_sweep']" in srv.output
    assert health["pool_version"] == 2 and again["episode_id"] == first["episode_id"]
    assert again["expert"] == first["expert"] == "mw_articulate" and out["expert"] == "mw_sweep"


def test_batch_invariant_server_gives_sixteen_robots_bitwise_the_same_actions():
    """16 robots send one (prompt, observation) again and again while others come and go with other
    experts and observations, so each request lands in batches of varying size and composition; with
    --batch-invariant every reply's actions are bitwise the same."""
    import threading

    import numpy as np

    from moira.client import WebsocketClient
    from moira.server.process import ServerProcess

    state = np.random.default_rng(3).uniform(-1, 1, size=39).astype(np.float32)
    prompt = "open the door by pulling its handle"
    others = ["press the button on the front of the box", "pick up the puck and place it at the goal",
              "reach the goal position with the gripper"]
    got: list[bytes] = []
    errors: list[BaseException] = []
    with ServerProcess(["--pool", "metaworld", "--batch-invariant"]) as srv:
        start = threading.Barrier(24)

        def probe() -> None:
            try:
                with WebsocketClient("127.0.0.1", srv.port, timeout=60) as ws:
                    start.wait(60)
                    for _ in range(15):
                        got.append(ws.infer({"observation/state": state, "prompt": prompt})["actions"].tobytes())
            except BaseException as err:  # noqa: BLE001
                errors.append(err)

        def other(k: int) -> None:
            rng = np.random.default_rng(k)
            try:
                with WebsocketClient("127.0.0.1", srv.port, timeout=60) as ws:
                    start.wait(60)
                    for i in range(int(rng.integers(5, 25))):
                        ws.infer({"observation/state": rng.uniform(-1, 1, 39).astype(np.float32),
                                  "prompt": others[(k + i) % 3]})
            except BaseException as err:  # noqa: BLE001
                errors.append(err)

        threads = [threading.Thread(target=probe) for _ in range(16)] + [threading.Thread(target=other, args=(k,))
                                                                           for k in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(180)
    assert not errors and len(got) == 16 * 15
    assert len(set(got)) == 1  # bitwise: the property the option promises
