"""One behaviour for every registry: duplicates refused, re-imports harmless, unknown names hinted."""

from __future__ import annotations

import pytest

from moira.errors import InputError, UnknownNameError
from moira.registry import Registry
from moira.routers.base import ROUTERS
from moira.routers.templates import TEMPLATES, PromptTemplate
from moira.serving.registry import REGIMES
from moira.tasks.catalog import CATALOGS


def test_duplicate_name_refused_same_object_again_harmless():
    reg: Registry[object] = Registry("widget")

    class A: ...

    class B: ...

    reg.register("a", A)
    reg.register("a", A)  # a re-import registers the same class again: one entry, no error
    assert reg.names() == ["a"]
    with pytest.raises(InputError, match=r"widget 'a' is registered twice"):
        reg.register("a", B)
    assert reg["a"] is A


def test_unknown_name_hints():
    reg: Registry[int] = Registry("widget")
    reg.register("alpha", 1)
    with pytest.raises(UnknownNameError, match=r"unknown widget 'alpah'.*Did you mean 'alpha'"):
        reg["alpah"]
    with pytest.raises(InputError):
        reg.register("  ", 2)


@pytest.mark.parametrize("registry,name", [(ROUTERS, "embedding"), (REGIMES, "multi-lora"), (CATALOGS, "libero")])
def test_every_builtin_registry_refuses_a_rival(registry, name):
    assert name in registry  # built-ins load on first lookup
    with pytest.raises(InputError, match="registered twice"):
        registry.register(name, object())


def test_template_registry_refuses_a_different_template_of_the_same_name():
    TEMPLATES.register("default", PromptTemplate(name="default"))  # equal value: harmless
    with pytest.raises(InputError, match="registered twice"):
        TEMPLATES.register("default", PromptTemplate(name="default", channel="other {description}"))
