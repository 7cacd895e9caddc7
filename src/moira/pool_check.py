"""``check_pool``: everything to fix in a pool before serving it, found in one go (``moira pools check``).

A pool that loads is valid, but it can still be one that never refuses anything, or whose weights are
not where it says. The findings, each with the field it is about and how to fix it:

- **error** (it cannot be served as it is): an adapter, backbone or policy folder that is missing or
  not in the format it claims, a sha256 that does not match;
- **warning** (it routes, but does not serve as intended): experts with no weights at all (no
  adapter, no policy: the pool routes to them but cannot serve them); no calibration for the router
  in use, or one made on other in-scope texts than the pool has now; fewer in-scope texts than
  calibration needs; examples without a task; specialists without examples; examples whose task the
  expert does not list; two experts with the same description;
- **note** (a choice worth knowing about): no fallback expert (abstentions are refused).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from moira.experts import ExpertPool

__all__ = ["Finding", "check_pool"]

Level = Literal["error", "warning", "note"]
#: Worst first.
LEVELS: tuple[Level, ...] = ("error", "warning", "note")


@dataclass(frozen=True)
class Finding:
    """One thing to fix (or know) about a pool."""

    level: Level
    #: The manifest field it is about ("experts.wipe.adapter", "calibration", ...).
    where: str
    #: What is wrong and how to fix it.
    message: str


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def _resolve(pool: ExpertPool, path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() or pool.root is None else pool.root / p


def _adapter_findings(pool: ExpertPool, where: str, ref: Any) -> list[Finding]:
    folder = _resolve(pool, ref.path)
    if not folder.is_dir():
        return [Finding("error", where, f"{folder} is not a folder: put the expert's PEFT adapter there "
                                         "(adapter_config.json + adapter_model.safetensors), or fix the path")]
    missing = [f for f in ("adapter_config.json", "adapter_model.safetensors") if not (folder / f).is_file()]
    if missing:
        return [Finding("error", where, f"{folder} has no {' or '.join(missing)}: a PEFT adapter folder holds both "
                                         "(PeftModel.save_pretrained writes them)")]
    if ref.sha256 and _sha256(folder / "adapter_model.safetensors") != ref.sha256:
        return [Finding("error", f"{where}.sha256", f"{folder / 'adapter_model.safetensors'} does not have the sha256 "
                                                     "the manifest names: the file changed; update sha256 or restore the file")]
    return []


def _weights_findings(pool: ExpertPool) -> list[Finding]:
    out: list[Finding] = []
    bb = pool.manifest.backbone
    adapters = [e.id for e in pool if e.adapter is not None]
    if adapters and (bb is None or bb.path is None or bb.kind != "metaworld-mlp"):
        kind = bb.kind if bb is not None else None
        out.append(Finding("error", "backbone", (
            f"experts {', '.join(adapters)} are adapters on backbone {kind!r}, which `moira serve` cannot build "
            "(the built-in kind with weights is 'metaworld-mlp', with backbone.path and backbone.config); serve "
            "adapters of another backbone as `policy: {kind: lerobot, path: <policy folder>, adapter: <adapter>}` "
            "(docs/lerobot.md) or behind a policy server (`policy: {kind: remote, url: ...}`)" if kind else
            f"experts {', '.join(adapters)} have adapters but the pool names no backbone to put them on")))
    if bb is not None and bb.path is not None:
        f = _resolve(pool, bb.path)
        if not f.is_file():
            out.append(Finding("error", "backbone.path", f"{f}: no such file (the backbone's weights)"))
        elif bb.sha256 and _sha256(f) != bb.sha256:
            out.append(Finding("error", "backbone.sha256", f"{f} does not have the sha256 the manifest names"))
    bare = []
    for e in pool:
        where = f"experts.{e.id}"
        if e.adapter is not None:
            out += _adapter_findings(pool, f"{where}.adapter", e.adapter)
        elif e.policy is not None:
            if e.policy.kind == "lerobot":
                folder = _resolve(pool, e.policy.path or "")
                if not (folder / "config.json").is_file():
                    out.append(Finding("error", f"{where}.policy.path", f"{folder} holds no LeRobot policy "
                                                                         "(config.json + model.safetensors)"))
                if e.policy.adapter is not None:
                    out += _adapter_findings(pool, f"{where}.policy.adapter", e.policy.adapter)
        else:
            bare.append(e.id)
    if bare:
        out.append(Finding("warning", "experts", f"{', '.join(bare)} {'has' if len(bare) == 1 else 'have'} no adapter "
                                                 "and no policy: the pool routes to them but cannot serve them; give "
                                                 "each an `adapter:` (on the backbone) or a `policy:`"))
    return out


def _text_findings(pool: ExpertPool) -> list[Finding]:
    out: list[Finding] = []
    for e in pool:
        where = f"experts.{e.id}"
        untasked = [x.instruction for x in e.examples if x.task is None]
        if untasked:
            out.append(Finding("warning", f"{where}.examples", f"{len(untasked)} example(s) without a task (e.g. "
                               f"{untasked[0]!r}): calibration skips them and leave-one-out cannot hide them; give each "
                               "a `task:`"))
        if not e.examples and e.id != pool.fallback:
            out.append(Finding("warning", f"{where}.examples", "no examples: the router knows this expert by its "
                               "descriptions alone, and calibration has no text of it; add the instructions it was "
                               "trained on, each with its task"))
        own = set(e.tasks) | set(e.held_out_tasks)
        foreign = sorted({x.task for x in e.examples if x.task is not None and x.task not in own})
        if foreign:
            owner = pool.task_owner
            said = ", ".join(f"{t!r}" + (f" (a task of {owner[t]!r})" if t in owner else "") for t in foreign)
            out.append(Finding("warning", f"{where}.tasks", f"its examples' task(s) {said} are not in its tasks: "
                               "list them under `tasks:` (evaluation reads the ground truth from there)"))
    seen: dict[str, str] = {}
    for e in pool:
        text = " ".join(e.descriptions.simple.lower().split())
        if text in seen:
            out.append(Finding("warning", f"experts.{e.id}.descriptions.simple", f"the same as {seen[text]!r}'s: the "
                               "router cannot tell the two apart by it; say what this expert does that the other does not"))
        seen.setdefault(text, e.id)
    return out


def _calibration_findings(pool: ExpertPool, router: Any, alpha: float) -> list[Finding]:
    from moira.errors import InputError
    from moira.experts.pool import pool_ref
    from moira.routers.base import find_calibration
    from moira.routers.calibration import calibration_warning, in_scope_texts, min_texts

    out: list[Finding] = []
    try:
        n = len(in_scope_texts(pool)[0])
    except InputError:
        n = 0
    need = min_texts(alpha)
    if n < need:
        out.append(Finding("warning", "in-scope texts", f"{n} in-scope text(s), and calibration at alpha {alpha:g} needs at "
                           f"least {need}: add examples with a task, or rephrasings under them (half of them count "
                           "twice); or calibrate at a larger --alpha"
                           + (f" (at least {1 / (n + 1):.2f} for {n})" if n else "")))
    warning = calibration_warning(pool, router)
    if warning is not None:
        out.append(Finding("warning", "calibration", warning))
        return out
    rec = find_calibration(pool, router.name, getattr(router, "model_name", ""))
    stage = getattr(router, "embedding", None)
    if rec is None and stage is not None:  # a cascade abstains on its embedding stage's record
        rec = find_calibration(pool, stage.name, stage.model_name)
    if rec is not None and n and rec.n != n:
        out.append(Finding("warning", "calibration", f"the record of {rec.router} was made on {rec.n} in-scope texts, "
                           f"the pool gives {n} now (experts, examples or rephrasings changed): run `moira calibrate --pool "
                           f"{pool_ref(pool)}` again"))
    return out


def check_pool(pool: ExpertPool, router: Any = None, alpha: float = 0.05) -> list[Finding]:
    """Everything to fix before serving ``pool``, worst first.

    Args:
        pool: a pool that loads (a manifest that does not is refused by ``load_pool``, every problem
            at once).
        router: the router it will be served with (``make_router(None, pool)``): its calibration is
            checked. None skips those checks.
        alpha: the abstention target the in-scope text count is checked against.
    """
    found = _weights_findings(pool) + _text_findings(pool)
    if router is not None:
        found += _calibration_findings(pool, router, alpha)
    if pool.fallback is None:
        found.append(Finding("note", "fallback", "no fallback expert: an instruction the router abstains on is refused "
                             "(the engine and the server answer it with an error); set `fallback:` to a generalist to "
                             "serve it instead"))
    return sorted(found, key=lambda f: LEVELS.index(f.level))
