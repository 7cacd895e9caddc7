"""`moira serve` and `moira bench server` are mounted, and refuse bad options with one error line
before loading any model."""

import socket

import pytest
from typer.testing import CliRunner

from moira.cli.main import app

runner = CliRunner()


@pytest.mark.parametrize("args", [["serve", "--help"], ["bench", "server", "--help"]])
def test_commands_are_mounted(args):
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and "--pool" in r.output


def test_serve_help_names_every_option():
    out = runner.invoke(app, ["serve", "--help"]).output
    for opt in ("--regime", "--host", "--port", "--token", "--max-batch", "--batch-window-ms", "--max-frame-bytes"):
        assert opt in out


def test_a_busy_port_is_one_error_line():
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        r = runner.invoke(app, ["serve", "--port", str(busy.getsockname()[1])])
    finally:
        busy.close()
    assert r.exit_code == 1 and r.output.count("error:") == 1 and "cannot listen" in r.output


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["serve", "--port", "99999"], "cannot listen"),
        (["serve", "--max-batch", "0", "--port", "0"], "max_batch must be at least 1"),
        (["serve", "--batch-window-ms", "-1", "--port", "0"], "batch_window_ms"),
        (["serve", "--host", "no-such-host.invalid", "--port", "0"], "cannot listen"),
        (["bench", "server", "--clients", "a,b"], "--clients"),
        (["bench", "server", "--clients", "0"], "positive"),
    ],
)
def test_bad_options_are_refused(args, match):
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "error:" in r.output and match in r.output, r.output


def test_a_server_process_that_cannot_start_says_why(tmp_path):
    from moira.errors import InputError
    from moira.server.process import ServerProcess

    with pytest.raises(InputError, match=r"exited with code 1 before listening: .*error: .*no-such-pool"):
        ServerProcess(["--pool", str(tmp_path / "no-such-pool.yaml")], timeout_s=60).start()


def test_a_server_process_output_is_drained_so_a_chatty_server_never_blocks(tmp_path, monkeypatch):
    """The child's output pipe is read for as long as it runs: 1 MB of logging (16 pipe buffers) after
    the banner must not stall it."""
    import subprocess
    import sys
    import textwrap
    import time

    from moira.server.process import ServerProcess

    fake = tmp_path / "fake_serve.py"
    fake.write_text(textwrap.dedent('''
        import sys, time
        print("moira serve: listening on ws://127.0.0.1:4242 (HTTP ...)", flush=True)
        print("moira serve: pool 'x', experts a, b", flush=True)
        for i in range(16_000):
            sys.stderr.write("warning " + "x" * 60 + "\\n")
        sys.stderr.flush()
        print("done", flush=True)
        time.sleep(60)
    '''))
    srv = ServerProcess([])
    real = subprocess.Popen
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: real([sys.executable, str(fake)], **kw))
    with srv:
        assert srv.port == 4242 and srv.banner[1].startswith("moira serve: pool")
        for _ in range(200):
            if srv.output.endswith("done"):
                break
            time.sleep(0.05)
        assert srv.output.endswith("done") and srv.alive
