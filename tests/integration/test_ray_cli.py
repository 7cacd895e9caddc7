"""``moira serve --ray`` end to end: it starts a local Ray cluster, serves the built-in pool through
the Ray ingress (the real client, one request), and SIGTERM shuts down everything it started."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.integration
pytest.importorskip("ray.serve")

STATE = "observation/state"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_moira_serve_ray_starts_a_cluster_serves_and_stops_on_sigterm(tmp_path):
    from moira.client import WebsocketClient

    port = _free_port()
    env = {**os.environ, "MOIRA_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "moira.cli.main", "serve", "--ray", "--port", str(port),
                             "--max-models-per-replica", "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "up to 2 adapters each" in line:
                break
        assert any("listening on ws://127.0.0.1" in ln for ln in lines), "".join(lines[-30:])
        with WebsocketClient("127.0.0.1", port, timeout=120) as policy:
            out = policy.infer({STATE: np.zeros(39, np.float32), "prompt": "press the button on the front of the box"})
        assert out["expert"] == "mw_press"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    # nothing it started is left: no Ray worker of this session keeps running
    time.sleep(2)
    left = subprocess.run(["pgrep", "-f", "ray::ServeReplica"], capture_output=True, text=True).stdout.split()
    assert not left, f"Ray Serve replicas still running: {left}"
