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
