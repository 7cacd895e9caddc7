"""``ExpertPool``: a validated manifest plus lookups; built-in pools are addressed by name."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Literal

import yaml
from pydantic import ValidationError

from moira.errors import PoolError, UnknownNameError
from moira.experts.manifest import DESCRIPTION_KINDS, ExpertSpec, PoolManifest, allowed_fields, plugin_problems
from moira.schemas import Problem, unknown_key_message

DescriptionKind = Literal["simple", "abstract", "examples", "all"]


def _shown(value: object) -> str:
    shown = repr(value)
    return shown if len(shown) <= 80 else shown[:77] + "..."


def _pydantic_problems(err: ValidationError) -> list[Problem]:
    """pydantic's errors as problems; an unknown field names the allowed ones ("did you mean")."""
    out = []
    for e in err.errors():
        parts = list(e["loc"])
        loc = ".".join(str(p) for p in parts) or "(top level)"
        if e["type"] == "extra_forbidden" and parts:
            where = ".".join(str(p) for p in parts[:-1])
            allowed = allowed_fields(parts[:-1])
            owner = f"of {where}" if where else "at the top level"
            out.append(Problem(loc, unknown_key_message(str(parts[-1]), allowed, "field", owner)))
        else:
            got = e.get("input")  # a whole mapping or list says nothing the field path does not
            out.append(Problem(loc, e["msg"].removeprefix("Value error, "), got, has_value=not isinstance(got, dict | list)))
    return out


def format_problems(source: str, problems: list[Problem]) -> str:
    """One line for one problem (``<file>: <field>: <what> (got <value>)``), else one line each."""
    lines = [f"{p.loc}: {p.message}" + (f" (got {_shown(p.value)})" if p.has_value else "") for p in problems]
    if len(lines) == 1:
        return f"{source}: invalid pool manifest: {lines[0]}"
    return "\n".join([f"{source}: invalid pool manifest ({len(lines)} problems)", *(f"  - {x}" for x in lines)])


class ExpertPool:
    """The experts a router chooses among.

    Args:
        manifest: the validated manifest.
        root: the folder relative adapter paths are resolved against.
        source: where the manifest came from, for messages.
    """

    def __init__(self, manifest: PoolManifest, root: Path | None = None, source: str = "<memory>"):
        self.manifest = manifest
        self.root = root
        self.source = source
        self._by_id = {e.id: e for e in manifest.experts}

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: object, root: Path | None = None, source: str = "<memory>") -> ExpertPool:
        """Validate ``data`` (the parsed YAML) into a pool, whole; errors name ``source``, field and value.

        Besides the manifest's own schema, ``routing.options`` are checked against the options
        of ``routing.router`` and ``backbone.config`` against the config of ``backbone.kind``
        (``moira.schemas``), so a typo fails here, in one line per problem.
        """
        if not isinstance(data, dict):
            raise PoolError(f"{source}: a pool manifest must be a mapping, got {type(data).__name__}")
        problems = plugin_problems(data)  # routing options and backbone config, per router / kind
        try:
            manifest = PoolManifest.model_validate(data)
        except ValidationError as err:
            problems = _pydantic_problems(err) + problems
        if problems:
            raise PoolError(format_problems(source, problems))
        return cls(manifest, root=root, source=source)

    @classmethod
    def from_file(cls, path: str | Path) -> ExpertPool:
        """Load a manifest from a YAML file."""
        path = Path(path)
        if not path.is_file():
            raise PoolError(f"{path}: no such pool file")
        try:
            # libyaml's loader where PyYAML has it: a 400-line manifest in 20 ms instead of 200.
            data = yaml.load(path.read_text(encoding="utf-8"), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        except yaml.YAMLError as err:
            raise PoolError(f"{path}: not valid YAML: {err}") from None
        return cls.from_dict(data, root=path.parent, source=str(path))

    # -- lookups ------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def ids(self) -> list[str]:
        return list(self._by_id)

    @property
    def experts(self) -> list[ExpertSpec]:
        return list(self.manifest.experts)

    @property
    def fallback(self) -> str | None:
        return self.manifest.fallback

    def __len__(self) -> int:
        return len(self._by_id)

    def __iter__(self) -> Iterator[ExpertSpec]:
        return iter(self.manifest.experts)

    def __contains__(self, expert_id: object) -> bool:
        return expert_id in self._by_id

    def __getitem__(self, expert_id: str) -> ExpertSpec:
        try:
            return self._by_id[expert_id]
        except KeyError:
            raise UnknownNameError(f"expert of pool {self.name!r}", expert_id, self._by_id) from None

    @cached_property
    def task_owner(self) -> dict[str, str]:
        """Task id → expert id, over trained and held-out tasks alike."""
        return {t: e.id for e in self for t in [*e.tasks, *e.held_out_tasks]}

    def expert_for_task(self, task: str) -> str:
        """The expert responsible for ``task`` (trained or held out)."""
        try:
            return self.task_owner[task]
        except KeyError:
            raise UnknownNameError(f"task of pool {self.name!r}", task, self.task_owner) from None

    def texts(self, kind: str) -> dict[str, list[str]]:
        """Each expert's router-facing texts of one description kind.

        ``simple`` / ``abstract``: one description each; ``examples``: the example instructions
        (falling back to the simple description for an expert without examples); ``all``: both
        descriptions and the examples.
        """
        if kind not in DESCRIPTION_KINDS:
            raise UnknownNameError("description kind", kind, DESCRIPTION_KINDS)
        out: dict[str, list[str]] = {}
        for e in self:
            ex = [x.instruction for x in e.examples]
            if kind == "simple":
                out[e.id] = [e.descriptions.simple]
            elif kind == "abstract":
                out[e.id] = [e.descriptions.abstract]
            elif kind == "examples":
                out[e.id] = ex or [e.descriptions.simple]
            else:
                out[e.id] = [e.descriptions.simple, e.descriptions.abstract, *ex]
        return out

    def adapter_path(self, expert_id: str) -> Path | None:
        """The absolute adapter folder of an expert, or None when it has none."""
        ref = self[expert_id].adapter
        if ref is None:
            return None
        p = Path(ref.path)
        if not p.is_absolute() and self.root is not None:
            p = self.root / p
        return p

    def fingerprint(self) -> str:
        """A content hash of the manifest (cache keys, result files)."""
        blob = json.dumps(self.manifest.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def to_dict(self) -> dict:
        return self.manifest.model_dump(mode="json")

    def with_experts(self, experts: list[ExpertSpec], name: str | None = None) -> ExpertPool:
        """A new pool with the same settings and other experts (synthetic benchmarks, shortlists)."""
        data = self.manifest.model_dump()
        data["experts"] = [e.model_dump() for e in experts]
        if data.get("fallback") not in {e.id for e in experts}:
            data["fallback"] = None
        if name:
            data["name"] = name
        return ExpertPool.from_dict(data, root=self.root, source=self.source)

    def __repr__(self) -> str:
        return f"ExpertPool({self.name!r}, experts={self.ids})"


# -- built-in pools -----------------------------------------------------------------------------
_BUILTIN = resources.files("moira.experts") / "pools"


def builtin_pool_names() -> list[str]:
    """Names of the pools shipped as package data."""
    names = []
    for entry in _BUILTIN.iterdir():
        if entry.is_dir() and (entry / "pool.yaml").is_file():
            names.append(entry.name)
        elif entry.name.endswith(".yaml"):
            names.append(entry.name.removesuffix(".yaml"))
    return sorted(names)


def pool_ref(pool: ExpertPool) -> str:
    """What names ``pool`` on the command line: a built-in pool's name, else its manifest's path."""
    try:
        with resources.as_file(_BUILTIN) as root:
            if Path(pool.source).resolve().is_relative_to(Path(root).resolve()):
                return pool.name
    except (OSError, ValueError):
        pass
    return pool.source


def load_pool(name_or_path: str | Path) -> ExpertPool:
    """Load a built-in pool by name, or a manifest by path (a YAML file or a folder with pool.yaml)."""
    p = Path(name_or_path)
    if p.suffix in {".yaml", ".yml"} or p.is_file():
        return ExpertPool.from_file(p)
    if p.is_dir():
        return ExpertPool.from_file(p / "pool.yaml")
    name = str(name_or_path)
    for candidate in (_BUILTIN / name / "pool.yaml", _BUILTIN / f"{name}.yaml"):
        if candidate.is_file():
            with resources.as_file(candidate) as real:
                return ExpertPool.from_file(real)
    raise UnknownNameError("pool", name, builtin_pool_names())
