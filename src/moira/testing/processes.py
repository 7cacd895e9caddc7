"""Real policy servers on loopback for tests: a ``moira serve`` process, or an app in a thread.

Usage::

    with moira_serve("--pool", "metaworld", "--token", "s3cret") as (proc, port):
        ...  # ws://127.0.0.1:<port>
    with serve_in_thread(build_app(engine, ServerConfig())) as port:
        ...
"""

from __future__ import annotations

import contextlib
import subprocess
import time
from collections.abc import Iterator

__all__ = ["moira_serve", "start_moira_serve", "stop_process"]


def start_moira_serve(*args: str, timeout_s: float = 180.0) -> tuple[subprocess.Popen, int]:
    """Start ``moira serve ARGS`` on a free loopback port (``moira.server.process.ServerProcess``);
    (process, the port it listens on). Stop it with ``stop_process``."""
    from moira.server.process import ServerProcess

    srv = ServerProcess(args, timeout_s=timeout_s).start()
    assert srv.proc is not None
    return srv.proc, srv.port


def stop_process(proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """Terminate ``proc`` (kill it if it does not exit in time)."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def moira_serve(*args: str) -> Iterator[tuple[subprocess.Popen, int]]:
    proc, port = start_moira_serve(*args)
    try:
        yield proc, port
    finally:
        stop_process(proc)


@contextlib.contextmanager
def serve_in_thread(app: object, start_timeout_s: float = 20.0, **config: object) -> Iterator[int]:
    """``app`` under a real uvicorn on a free loopback port, in a daemon thread; yields the port.

    Args:
        app: the ASGI app (``moira.server.app.build_app``).
        start_timeout_s: how long to wait for the server to listen before failing (a hang guard).
        **config: further ``uvicorn.Config`` options (``lifespan``, ``ws_per_message_deflate``, ...).
    """
    import threading

    import uvicorn

    from moira.server.app import bind

    sock = bind("127.0.0.1", 0)
    srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", **config))
    t = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    t.start()
    t0 = time.monotonic()
    while not srv.started:
        if time.monotonic() - t0 > start_timeout_s or not t.is_alive():
            srv.should_exit = True
            sock.close()
            raise RuntimeError("the test server did not start")
        time.sleep(0.01)
    try:
        yield sock.getsockname()[1]
    finally:
        srv.should_exit = True
        t.join(10)
        sock.close()
