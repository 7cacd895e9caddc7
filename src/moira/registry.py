"""``Registry``: the one way MoIRA maps names to pluggable things (routers, regimes, task catalogues).

Every registry behaves the same:

* a name is registered where the thing is defined (``@register_router("embedding")``);
* registering a name that is already taken by *another* object raises ``InputError`` naming both,
  so two plug-ins can never silently shadow each other; registering the same object again (a module
  re-imported, e.g. by a test reloading it) is harmless and keeps one entry;
* a lookup of an unknown name raises ``UnknownNameError`` with "did you mean" and the known names;
* built-in modules are imported on first lookup, so ``make_regime("disk-swap", ...)`` works without
  importing ``moira.serving.disk_swap`` first.

Usage::

    REGIMES = Registry("serving regime", builtin=("moira.serving.resident", ...))
    REGIMES.register("resident", ResidentRegime)
    cls = REGIMES["resident"]
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from typing import Any, Generic, TypeVar

from moira.errors import InputError, UnknownNameError

T = TypeVar("T")


def _identity(obj: Any) -> str:
    """Where a class or function is defined (equal for one re-created by a re-import), else its repr."""
    if hasattr(obj, "__qualname__"):
        return f"{getattr(obj, '__module__', '?')}.{obj.__qualname__}"
    return repr(obj)


def _same(old: Any, new: Any) -> bool:
    """Whether a second registration is the first one again (a re-import), not a rival."""
    if old is new:
        return True
    if hasattr(old, "__qualname__") and hasattr(new, "__qualname__"):
        return _identity(old) == _identity(new)
    return old == new  # data entries (prompt templates): equal values are the same entry


class Registry(Generic[T]):
    """Names → objects of one kind.

    Args:
        kind: what the entries are, for messages ("router", "serving regime", "task catalogue").
        builtin: modules whose import registers the built-in entries (imported on first lookup; a
            module that does not exist is skipped, one whose own imports fail is an error).
    """

    def __init__(self, kind: str, builtin: tuple[str, ...] = ()):
        self.kind = kind
        self._builtin = builtin
        self._loaded = False
        self._items: dict[str, T] = {}

    def register(self, name: str, obj: T) -> T:
        """Add ``obj`` under ``name``; see the module docstring for duplicates."""
        if not isinstance(name, str) or not name.strip():
            raise InputError(f"a {self.kind} name must be a non-empty string, got {name!r}")
        old = self._items.get(name)
        if old is not None and not _same(old, obj):
            raise InputError(
                f"{self.kind} {name!r} is registered twice: by {_identity(old)} and by {_identity(obj)}; "
                "pick another name"
            )
        self._items[name] = obj
        return obj

    def unregister(self, name: str) -> None:
        """Remove ``name`` (a plug-in unloaded, a test cleaning up); an unknown name is ignored."""
        self._items.pop(name, None)

    def _load_builtin(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for module in self._builtin:
            try:
                importlib.import_module(module)
            except ModuleNotFoundError as err:
                if err.name != module:  # the module exists but one of its imports is missing
                    raise

    def __getitem__(self, name: str) -> T:
        self._load_builtin()
        try:
            return self._items[name]
        except (KeyError, TypeError):
            raise UnknownNameError(self.kind, str(name), self._items) from None

    def __contains__(self, name: object) -> bool:
        self._load_builtin()
        return name in self._items

    def __iter__(self) -> Iterator[str]:
        self._load_builtin()
        return iter(list(self._items))

    def names(self) -> list[str]:
        """Registered names, in registration order."""
        self._load_builtin()
        return list(self._items)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._items)})"
