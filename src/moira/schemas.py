"""The option schemas of pluggable things, below every package that declares or reads them.

A pool manifest names a router (``routing.router``) with its options (``routing.options``) and a
backbone kind (``backbone.kind``) with its settings (``backbone.config``). Those schemas are
declared where each router and backbone is defined (``routers/``, ``policies/``), but the manifest
is validated in ``experts/``, which must not import either (routers import experts). So the
schemas meet here, in two registries that sit below all three packages:

* ``ROUTER_OPTIONS``: router name → a pydantic model of what a manifest may set for it (filled by
  ``moira.routers.base.register_router(name, options=...)``);
* ``BACKBONE_CONFIGS``: backbone kind → its config class (a frozen dataclass or pydantic model;
  filled by ``register_backbone_config``).

Like every ``Registry``, each imports its built-in modules by name on first lookup, so validating
a manifest never needs an import of ``moira.routers`` at module level, and a router or backbone
from a plug-in validates the same way as a built-in one.

``check_schema`` turns a mapping and a schema into problems (field path, message, offending value)
for the manifest's one-line-per-problem error.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from moira.registry import Registry

# The modules that register the built-in routers (imported on the first lookup of either registry).
ROUTER_MODULES: tuple[str, ...] = ("moira.routers.embedding", "moira.routers.prompt", "moira.routers.cascade")
# The modules that register the built-in backbone config classes (torch-free on purpose: loading a
# manifest must not import torch).
BACKBONE_MODULES: tuple[str, ...] = ("moira.policies.metaworld_config",)

#: Router name → the pydantic model of its manifest options.
ROUTER_OPTIONS: Registry[type] = Registry("router", builtin=ROUTER_MODULES)
#: Backbone kind → its config class. A kind not registered here is a display-only name (a remote
#: or external backbone such as ``pi0-base``) whose config nothing reads.
BACKBONE_CONFIGS: Registry[type] = Registry("backbone kind", builtin=BACKBONE_MODULES)


def register_backbone_config(kind: str, config_cls: type) -> type:
    """Declare the ``backbone.config`` schema of a backbone kind (call it where the class is defined)."""
    BACKBONE_CONFIGS.register(kind, config_cls)
    return config_cls


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a mapping: where, what, and the value received (if it means anything)."""

    # Dotted field path inside the checked mapping ("temperature", "0.instruction").
    loc: str
    message: str
    # The offending value, or None when the message already says it (an unknown key).
    value: Any = None
    has_value: bool = False


def schema_fields(schema: type) -> list[str]:
    """The field names a schema accepts (pydantic model or dataclass), in declaration order."""
    if dataclasses.is_dataclass(schema):
        return [f.name for f in dataclasses.fields(schema)]
    fields = getattr(schema, "model_fields", None)
    if fields is None:
        raise TypeError(f"{schema!r} is neither a pydantic model nor a dataclass")
    return list(fields)


def unknown_key_message(key: str, allowed: list[str], what: str, owner: str = "") -> str:
    """``unknown option 'temprature' of router 'embedding'. Did you mean 'temperature'? Allowed: ...``.

    Args:
        key: the key received.
        allowed: the keys that would have been accepted.
        what: what a key is called ("option", "field").
        owner: whose keys they are ("of router 'embedding'"), or empty.
    """
    close = difflib.get_close_matches(key, allowed, n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    of = f" {owner}" if owner else ""
    return f"unknown {what} {key!r}{of}.{hint} Allowed: {', '.join(sorted(allowed)) or '(none)'}."


def check_schema(schema: type, data: Mapping[str, Any], what: str, owner: str = "") -> list[Problem]:
    """Validate ``data`` against ``schema`` strictly (no type coercion): the list of problems.

    Args:
        schema: a pydantic model or a dataclass (its ``__post_init__`` checks run too).
        data: the mapping to check, e.g. a manifest's ``routing.options``.
        what, owner: how an unknown key is named in messages ("option", "of router 'embedding'").
    """
    from pydantic import ValidationError

    allowed = schema_fields(schema)
    problems = [Problem(str(k), unknown_key_message(str(k), allowed, what, owner)) for k in data if k not in allowed]
    known = {k: v for k, v in data.items() if k in allowed}
    try:
        _strict_model(schema).model_validate(known)
    except ValidationError as err:
        for e in err.errors():
            loc = ".".join(str(p) for p in e["loc"])
            msg = e["msg"].removeprefix("Value error, ")
            problems.append(Problem(loc, msg, e.get("input"), has_value=bool(e["loc"])))
        return problems
    if dataclasses.is_dataclass(schema):
        try:  # the class's own checks (__post_init__), on values whose types are already right
            schema(**known)
        except (TypeError, ValueError) as err:
            problems.append(Problem("", str(err)))
    return problems


@functools.cache
def _strict_model(schema: type) -> type:
    """A pydantic model of ``schema``'s fields that refuses type coercion (``"64"`` is not 64)."""
    from pydantic import ConfigDict, create_model

    if not dataclasses.is_dataclass(schema):
        return schema  # a pydantic model sets its own config (RouterOptions: strict, extra="forbid")
    hints = typing.get_type_hints(schema)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(schema):
        default = f.default if f.default is not dataclasses.MISSING else ...
        if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        fields[f.name] = (hints[f.name], default)
    return create_model(schema.__name__, __config__=ConfigDict(strict=True, extra="ignore"), **fields)
