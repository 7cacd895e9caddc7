"""MoIRA's errors. Every error a user can cause is a ``MoiraError``; the CLI prints its message and
exits non-zero, without a traceback.

    MoiraError
    ├── InputError              a bad instruction, argument or option value
    │   └── AbstentionError     no expert fits the instruction and there is no fallback to take it
    ├── ConfigError             a file the user gave (or we ship) does not validate
    │   ├── PoolError           an expert-pool manifest
    │   └── TaskSetError        a task set (JSON Lines, LeRobot ``meta/tasks.*``)
    ├── UnknownNameError        a registry lookup failed ("did you mean ...")
    ├── MissingDependencyError  an optional package or a bundled model package is not installed
    ├── BackendError            a model backend failed at run time
    │   ├── EndpointError       an HTTP endpoint (OpenAI-compatible LM server) is unreachable or answered badly
    │   └── CapacityError       a limit is reached (live episodes, a one-episode policy in use): try again later
    └── AdapterError            an adapter file is missing, corrupt or does not fit its backbone
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class MoiraError(Exception):
    """Base class of every error MoIRA raises on purpose."""


class InputError(MoiraError, ValueError):
    """A bad instruction, argument or option value."""


class AbstentionError(InputError):
    """The router abstained (no expert fits the instruction) and no fallback expert takes it."""


class ConfigError(MoiraError, ValueError):
    """A configuration file does not validate."""


class PoolError(ConfigError):
    """An expert-pool manifest does not validate."""


class TaskSetError(ConfigError):
    """A task set does not validate or names something that does not exist."""


class UnknownNameError(MoiraError, KeyError):
    """A name is not in a registry; the message lists the close matches and all known names."""

    def __init__(self, kind: str, name: str, known: Iterable[str]):
        known = sorted(known)
        close = difflib.get_close_matches(name, known, n=3)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        self.kind, self.name, self.known = kind, name, known
        super().__init__(f"unknown {kind} {name!r}.{hint} Known: {', '.join(known) or '(none)'}.")

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]


class MissingDependencyError(MoiraError, ImportError):
    """An optional package, or a package that ships a bundled model, is not installed."""


class BackendError(MoiraError, RuntimeError):
    """A model backend failed at run time."""


class EndpointError(BackendError):
    """An HTTP endpoint is unreachable or answered with something we cannot use."""


class CapacityError(BackendError):
    """A limit is reached (the live episodes a server holds, a policy that serves one episode at a
    time): nothing is wrong with the request; try again later (HTTP 503, websocket close 1013)."""


class AdapterError(MoiraError, ValueError):
    """An adapter is missing, corrupt, unsafe (pickle) or does not fit the backbone."""


def require_package(module: str, pip_name: str | None = None, purpose: str = "") -> None:
    """Fail with one clear message when ``module`` cannot be imported.

    Args:
        module: the importable module name.
        pip_name: what to ``pip install`` (defaults to ``module``).
        purpose: what the package is needed for, for the message.
    """
    import importlib.util

    if importlib.util.find_spec(module) is None:
        why = f" (needed for {purpose})" if purpose else ""
        raise MissingDependencyError(
            f"the Python package {module!r} is not installed{why}; install it with "
            f"`pip install {pip_name or module}`"
        )
