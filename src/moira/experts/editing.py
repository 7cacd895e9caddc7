"""Grow and shrink a pool on disk: ``add_expert`` and ``remove_expert`` (``moira pools add-expert``).

Adding an expert is editing a manifest, never retraining a router (DESIGN.md): the adapter folder is
copied into the pool (``adapters/<id>/``) and its sha256 recorded, the adapter is checked against
the pool's backbone exactly as the serving regimes check it (``moira.serving.adapters.inspect_adapter``:
PEFT config, target modules and shapes), its descriptions and example instructions are written, the
abstention threshold of the pool's default router is recalibrated (``moira.routers.calibration``) on
the grown pool, and the whole manifest is validated before anything is written.

Every refusal happens before the first write, so a refused edit leaves the pool folder byte-identical.
Writes are atomic: the adapter is copied into a temporary folder inside ``adapters/`` and renamed into
place, then the manifest is written to a temporary file and ``os.replace``-d over ``pool.yaml``; a
failure between the two removes the copied adapter again. The result is the new, validated
``ExpertPool`` as it is on disk: a running server reloads from it (``load_pool(pool.source)``).

Only a pool on disk can be edited. A built-in pool is package data; copy it out first (its folder,
or ``moira pools show NAME > my-pool/pool.yaml`` for a single-file pool).

The manifest is rewritten with ``yaml.safe_dump``: comments other than the calibration block's are
not kept.

Imports of the serving and router layers are lazy: ``moira.experts`` stays importable without torch,
and only an edit pays for the backbone and the router it needs.

Usage::

    from moira.experts.editing import add_expert, remove_expert, read_examples
    pool = add_expert("my-pool", "mw_drawer", adapter="runs/drawer-adapter",
                      description="opens and closes drawers", abstract="moves sliding fixtures",
                      examples=read_examples("drawer.txt"))
    pool = remove_expert("my-pool", "mw_drawer")
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from pydantic import ValidationError

from moira.errors import AdapterError, InputError, PoolError
from moira.experts.manifest import Example
from moira.experts.pool import ExpertPool, builtin_pool_names

__all__ = ["EditResult", "add_expert", "pool_manifest_path", "read_examples", "remove_expert"]

#: Where an added expert's adapter folder goes, relative to the pool folder.
ADAPTERS_DIR = "adapters"
#: The calibration target when the pool has no record for its default router yet.
DEFAULT_ALPHA = 0.05


@dataclass(frozen=True)
class EditResult:
    """What an edit did (the CLI prints it; a server reloads from ``pool.source``)."""

    # The pool as written and validated on disk.
    pool: ExpertPool
    # The expert added or removed.
    expert_id: str
    # The calibration records written for the default router (empty: none could be computed).
    calibration: tuple[dict[str, Any], ...]
    # Routers whose calibration records were kept from before the edit (computed on the old
    # expert set; rerun `moira calibrate --router NAME` for them).
    stale_calibration: tuple[str, ...]
    # The adapter folder written (add) or removed (remove), if any.
    adapter_dir: Path | None
    # Why the default router could not be recalibrated (too few in-scope texts): the edit is written
    # without its calibration, so the pool does not abstain until ``moira calibrate`` can run.
    uncalibrated: str | None = None


# -- inputs -----------------------------------------------------------------------------------------
def read_examples(path: str | Path) -> list[Example]:
    """Example instructions from a file: one instruction per line, or JSON Lines objects with
    ``instruction`` (and optionally ``task``). Blank lines and ``#`` comment lines are skipped.

    Raises:
        InputError: the file is missing, empty, or a line does not parse (the message names the line).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read the examples file ({err})") from None
    out: list[Example] = []
    for n, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("{"):
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as err:
                raise InputError(f"{path}:{n}: not a JSON object ({err.msg}); write one instruction per line, or "
                                 '{"instruction": "...", "task": "..."} per line') from None
            unknown = sorted(set(obj) - {"instruction", "task"}) if isinstance(obj, dict) else []
            if not isinstance(obj, dict) or unknown or not isinstance(obj.get("instruction"), str) \
                    or not obj["instruction"].strip() or not isinstance(obj.get("task", ""), str | None):
                why = f"unknown key(s) {unknown}" if unknown else "needs a non-empty string 'instruction' (and an optional string 'task')"
                raise InputError(f"{path}:{n}: {why}; got {line[:80]!r}")
            out.append(Example(instruction=obj["instruction"].strip(), task=obj.get("task") or None))
        else:
            out.append(Example(instruction=line))
    if not out:
        raise InputError(f"{path}: no example instructions (write one per line, or JSON Lines with 'instruction')")
    return out


def pool_manifest_path(pool: str | Path) -> Path:
    """The ``pool.yaml`` an edit of ``pool`` (a folder, a manifest path) writes.

    Raises:
        InputError: ``pool`` names a built-in pool, or a file inside the package's pool data, or
            nothing on disk.
    """
    p = Path(pool)
    builtin_root = Path(str(resources.files("moira.experts") / "pools")).resolve()
    if not p.exists() and str(pool) in builtin_pool_names():
        raise InputError(_builtin_message(str(pool), builtin_root))
    path = p / "pool.yaml" if p.is_dir() else p
    if not path.is_file():
        raise InputError(f"{path}: no such pool manifest; give a pool folder holding pool.yaml, or a pool.yaml path")
    real = path.resolve()
    if builtin_root in real.parents:
        name = real.parent.name if real.name == "pool.yaml" else real.stem
        raise InputError(_builtin_message(name, builtin_root))
    return path


def _builtin_message(name: str, root: Path) -> str:
    src = root / name if (root / name).is_dir() else root / f"{name}.yaml"
    how = (f"cp -r {src} my-pool" if src.is_dir() else f"mkdir my-pool && cp {src} my-pool/pool.yaml "
           f"(or `moira pools show {name} > my-pool/pool.yaml`)")
    return (f"pool {name!r} is a built-in pool (package data), which is never edited in place; copy it out "
            f"first, e.g. `{how}`, then edit my-pool")


def _check_writable(folder: Path, manifest: Path) -> None:
    for target in (folder, manifest):
        if not os.access(target, os.W_OK):
            raise InputError(f"{target}: not writable, so the pool cannot be edited; fix its permissions "
                             "or copy the pool somewhere writable")
    adapters = folder / ADAPTERS_DIR
    if adapters.exists() and not os.access(adapters, os.W_OK):
        raise InputError(f"{adapters}: not writable, so no adapter can be added; fix its permissions")


# -- the adapter against the pool's backbone --------------------------------------------------------
def check_adapter(pool: ExpertPool, folder: str | Path) -> str:
    """Validate a PEFT adapter folder against ``pool``'s backbone as the serving regimes do; its sha256.

    Raises:
        AdapterError: the folder is not a plain LoRA adapter in safetensors, or it does not fit the
            backbone (targets, shapes), or the pool's backbone has no weights to check it against.
    """
    from moira.serving.peft_config import adapter_files

    folder = Path(folder)
    _config, weights = adapter_files(folder)
    bb = pool.manifest.backbone
    if bb is None or bb.path is None:
        raise AdapterError(f"pool {pool.name!r} names no backbone weights, so adapter {folder} cannot be checked "
                           "against them; give the pool a backbone (backbone.path), or add a policy expert instead")
    if bb.kind != "metaworld-mlp":
        raise AdapterError(f"pool {pool.name!r}: no built-in loader for backbone kind {bb.kind!r} to check adapter "
                           f"{folder} against (known: metaworld-mlp)")
    from moira.policies.metaworld_mlp import load_backbone
    from moira.provenance import sha256_file
    from moira.serving.adapters import inspect_adapter

    root = pool.root or Path(".")
    net = load_backbone(root / bb.path if not Path(bb.path).is_absolute() else Path(bb.path), bb.config, bb.sha256)
    inspect_adapter(folder, net)
    return sha256_file(weights)


# -- calibration ------------------------------------------------------------------------------------
def _recalibrate(data: dict[str, Any], root: Path, source: str, alpha: float | None,
                 router_factory: Callable[[ExpertPool], Any] | None
                 ) -> tuple[list[dict], list[dict], list[str], str | None]:
    """(all calibration records, the new ones, routers left stale, why the default router has none)
    for the edited manifest ``data``. A pool with too few in-scope texts for a threshold at its own
    target is edited all the same (an ``alpha`` asked for is refused): its default router's old
    record, computed on the old expert set, is dropped."""
    from moira.routers.calibration import calibration_records

    pool = ExpertPool.from_dict(data, root=root, source=source)
    if router_factory is None:
        from moira.routers import make_router

        router = make_router(None, pool, calibrated=False)
    else:
        router = router_factory(pool)
    old = list(pool.manifest.calibration)
    mine = [c for c in old if c.router == router.name and c.model == router.model_name]
    a = alpha if alpha is not None else (mine[0].alpha if mine else DEFAULT_ALPHA)
    why = None
    try:
        new = calibration_records(router, alpha=a)
    except InputError as err:  # too few in-scope texts (examples with a task, rephrasings) for alpha
        if alpha is not None or "in-scope texts" not in str(err):
            raise  # a target the user asked for and the pool cannot meet is refused
        new, why = [], str(err)
    keys = {(r["router"], r["model"]) for r in new} or {(router.name, router.model_name)}
    kept = [c.model_dump() for c in old if (c.router, c.model) not in keys]
    return kept + new, new, sorted({c["router"] for c in kept}), why


# -- writing ----------------------------------------------------------------------------------------
def _render(data: dict[str, Any]) -> str:
    from moira.routers.calibration import CALIBRATION_COMMENT

    text = yaml.safe_dump(data, sort_keys=False, width=120, allow_unicode=True)
    return text.replace("\ncalibration:\n", f"\n{CALIBRATION_COMMENT}\ncalibration:\n", 1)


def _write_manifest(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, validate it, then ``os.replace`` it over."""
    fd, tmp = tempfile.mkstemp(prefix=".pool-", suffix=".yaml.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        ExpertPool.from_file(tmp)  # the very bytes that go into place
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o777)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _raw(path: Path) -> dict[str, Any]:
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise PoolError(f"{path}: a pool manifest must be a mapping")
    return data


def add_expert(
    pool: str | Path,
    expert_id: str,
    *,
    description: str,
    abstract: str,
    examples: Sequence[Example | str | dict] = (),
    adapter: str | Path | None = None,
    policy: dict[str, Any] | None = None,
    name: str | None = None,
    tasks: Sequence[str] | None = None,
    held_out_tasks: Sequence[str] = (),
    tags: Sequence[str] = (),
    meta: dict[str, Any] | None = None,
    alpha: float | None = None,
    router_factory: Callable[[ExpertPool], Any] | None = None,
) -> EditResult:
    """Add one expert to the pool on disk and return the new pool, validated, as written.

    Args:
        pool: the pool folder (holding ``pool.yaml``) or its manifest path.
        expert_id: the new expert's id (letters, digits, ``_.-``); must not be taken.
        description: the simple meta-description (literal actions and objects).
        abstract: the abstract meta-description (intent, no object names).
        examples: instructions the expert was trained on (``Example``, strings, or mappings).
        adapter: a PEFT LoRA adapter folder trained on the pool's backbone; copied to ``adapters/<id>/``.
        policy: instead of ``adapter``, a policy of the expert's own (the manifest's ``policy:`` mapping).
        name: a display name (default: the id).
        tasks: benchmark task ids the expert is responsible for (default: the examples' tasks, in order).
        held_out_tasks: tasks of the expert's family it was not trained on.
        tags, meta: written as given.
        alpha: the calibration target (default: the pool's current record's for its default router, else 0.05).
        router_factory: builds the router to calibrate from the grown pool (default: the pool's
            default router, uncalibrated, ``make_router(None, pool, calibrated=False)``; tests pass doubles).

    Raises:
        InputError: a built-in pool, an unwritable pool, an id that is taken, bad examples or options.
        AdapterError: the adapter is missing, unsafe, not plain LoRA, or does not fit the backbone.
        PoolError: the grown manifest does not validate (the message names the field).
    """
    path = pool_manifest_path(pool)
    folder = path.parent
    current = ExpertPool.from_file(path)
    _check_writable(folder, path)
    if expert_id in current:
        raise InputError(f"expert id {expert_id!r} is taken in pool {current.name!r} (ids: {', '.join(current.ids)}); "
                         "choose another id, or remove that expert first (`moira pools remove-expert`)")
    if (adapter is None) == (policy is None):
        raise InputError("an expert needs exactly one of an adapter folder (--adapter) or a policy of its own")
    try:
        exs = [e if isinstance(e, Example) else Example(instruction=e) if isinstance(e, str) else Example.model_validate(e)
               for e in examples]
    except ValidationError as err:
        first = err.errors()[0]
        raise InputError(f"example instructions: {first['msg']} (got {first.get('input')!r})") from None
    task_list = list(tasks) if tasks is not None else list(dict.fromkeys(e.task for e in exs if e.task))
    entry: dict[str, Any] = {"id": expert_id, "name": name or expert_id,
                             "descriptions": {"simple": description, "abstract": abstract},
                             "examples": [e.model_dump(exclude_none=True) for e in exs],
                             "tasks": task_list, "held_out_tasks": list(held_out_tasks)}
    dest: Path | None = None
    if adapter is not None:
        dest = folder / ADAPTERS_DIR / expert_id
        if dest.exists():
            raise InputError(f"{dest} already exists, though no expert {expert_id!r} names it; remove that folder "
                             "or choose another id")
        sha = check_adapter(current, adapter)
        entry["adapter"] = {"path": f"{ADAPTERS_DIR}/{expert_id}", "format": "peft", "sha256": sha}
    else:
        entry["policy"] = dict(policy)  # type: ignore[arg-type]
    if tags:
        entry["tags"] = list(tags)
    if meta:
        entry["meta"] = dict(meta)
    data = _raw(path)
    data["experts"] = [*data.get("experts", []), entry]
    ExpertPool.from_dict(data, root=folder, source=f"{path} (with expert {expert_id!r} added)")
    records, new, stale, why = _recalibrate(data, folder, str(path), alpha, router_factory)
    data["calibration"] = records
    text = _render(_ordered(data))
    # -- nothing was written above this line -------------------------------------------------
    made = not (folder / ADAPTERS_DIR).exists()
    if dest is not None:
        _copy_adapter(Path(adapter), dest)  # type: ignore[arg-type]
    try:
        if dest is not None:
            got = check_adapter(current, dest)
            if got != entry["adapter"]["sha256"]:
                raise AdapterError(f"{adapter}: the adapter changed while it was copied (sha256 {got[:12]}… vs "
                                   f"{entry['adapter']['sha256'][:12]}…); try again")
        _write_manifest(path, text)
    except BaseException:
        if dest is not None:
            shutil.rmtree(dest.parent if made else dest, ignore_errors=True)
        raise
    return EditResult(ExpertPool.from_file(path), expert_id, tuple(new), tuple(stale), dest, why)


def remove_expert(
    pool: str | Path,
    expert_id: str,
    *,
    alpha: float | None = None,
    router_factory: Callable[[ExpertPool], Any] | None = None,
) -> EditResult:
    """Remove one expert from the pool on disk (and its adapter folder, when the pool holds it under
    ``adapters/<id>/``), recalibrate the default router, and return the new pool as written.

    Raises:
        InputError: a built-in or unwritable pool, an unknown id, the pool's last expert, or its fallback.
        PoolError: the shrunk manifest does not validate.
    """
    path = pool_manifest_path(pool)
    folder = path.parent
    current = ExpertPool.from_file(path)
    _check_writable(folder, path)
    if expert_id not in current:
        raise InputError(f"pool {current.name!r} has no expert {expert_id!r} (ids: {', '.join(current.ids)})")
    if len(current) == 1:
        raise InputError(f"{expert_id!r} is the only expert of pool {current.name!r}; a pool needs at least one")
    if current.fallback == expert_id:
        raise InputError(f"{expert_id!r} is the fallback of pool {current.name!r}; set another fallback in "
                         f"{path} first")
    data = _raw(path)
    data["experts"] = [e for e in data["experts"] if e.get("id") != expert_id]
    ExpertPool.from_dict(data, root=folder, source=f"{path} (with expert {expert_id!r} removed)")
    records, new, stale, why = _recalibrate(data, folder, str(path), alpha, router_factory)
    data["calibration"] = records
    text = _render(_ordered(data))
    own = current.adapter_path(expert_id)
    mine = own if own is not None and own.resolve().parent == (folder / ADAPTERS_DIR).resolve() else None
    _write_manifest(path, text)
    if mine is not None and mine.is_dir():
        # The manifest no longer names it: a failure here leaves an unused folder, never a broken pool.
        trash = mine.with_name(f".removed-{expert_id}-{os.getpid()}")
        os.replace(mine, trash)
        shutil.rmtree(trash, ignore_errors=True)
    return EditResult(ExpertPool.from_file(path), expert_id, tuple(new), tuple(stale), mine, why)


def _ordered(data: dict[str, Any]) -> dict[str, Any]:
    """The manifest's keys in the order training writes them (calibration before experts)."""
    order = ["name", "description", "backbone", "fallback", "routing", "confidence_threshold", "calibration", "experts"]
    out = {k: data[k] for k in order if k in data}
    out.update({k: v for k, v in data.items() if k not in out})
    return out


def _copy_adapter(src: Path, dest: Path) -> None:
    """Copy the adapter folder into a temporary folder beside ``dest``, then rename it into place."""
    made = not dest.parent.exists()
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".adding-{dest.name}-", dir=dest.parent))
    try:
        shutil.copytree(src, tmp, dirs_exist_ok=True)
        os.chmod(tmp, 0o755)  # mkdtemp's 0o700 would hide the adapter from a server run by another user
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if made:
            shutil.rmtree(dest.parent, ignore_errors=True)
        raise


