"""Train the Meta-World pool: a thin generalist backbone, one LoRA adapter per family, a joint adapter.

The recipe mirrors the paper's: the backbone is pretrained broadly and thinly (every trained task,
``backbone_demos_per_task`` demonstrations, a short schedule) so it is a weak generalist, like
pi0-base; each specialist is a PEFT LoRA adapter fine-tuned only on its family's trained tasks;
the joint generalist adapter is fine-tuned on the union of those tasks with the **same** step
budget as one specialist. Held-out tasks are seen by nothing (``backbone_sees_held_out=False``).

Usage::

    from moira.train.metaworld import TrainConfig, train_pool
    pool_dir = train_pool(TrainConfig(dataset="data/mw", out="pools/metaworld"))

Everything is seeded: the same dataset and config give the same files (on the same torch build).
"""

from __future__ import annotations

import copy
import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn

from moira.data.lerobot import Episode, read_lerobot
from moira.errors import ConfigError, InputError
from moira.policies.metaworld_mlp import LORA_TARGETS, MetaWorldMLP, MetaWorldMLPConfig, TextCache, save_backbone
from moira.provenance import sha256_file

GENERALIST_ID = "mw_generalist"
# Extra joint adapters that isolate routing from compute and capacity (``TrainConfig.baselines``):
# ``compute``: as many steps as all specialists together (n_families x adapter_steps), same rank;
# ``params``: as many LoRA parameters as all specialists together (rank n_families x lora_rank), same steps.
BASELINE_IDS = {"compute": "mw_generalist_compute", "params": "mw_generalist_params"}
# Held-out folds: fold 0 is the catalogue's (the shipped pool's); folds 1-3 hold out one other task
# per family each (disjoint, each with a trained sibling), so three seeds trained on folds 1-3
# evaluate 12 distinct held-out tasks. Chosen by the sibling rule before any evaluation.
HELD_OUT_FOLDS: dict[int, tuple[str, ...] | None] = {
    0: None,
    1: ("door-close-v3", "button-press-topdown-wall-v3", "pick-out-of-hole-v3", "push-back-v3"),
    2: ("drawer-close-v3", "handle-press-side-v3", "shelf-place-v3", "plate-slide-side-v3"),
    3: ("faucet-close-v3", "handle-pull-side-v3", "stick-pull-v3", "reach-wall-v3"),
}

# Router-facing texts, written by hand: simple = literal actions and objects, abstract = intent.
DESCRIPTIONS: dict[str, dict[str, str]] = {
    "articulate": {
        "name": "Articulated open/close specialist",
        "simple": "opens and closes doors, drawers, windows, faucets and box lids, and turns a door's lock knob to lock or unlock it",
        "abstract": "changes the state of hinged, sliding or rotating fixtures between open and closed by moving them along their joint",
    },
    "press": {
        "name": "Press/pull/turn specialist",
        "simple": "presses buttons from the front or from above, presses or pulls handles up and down, pulls a lever and turns a dial",
        "abstract": "actuates controls by applying force in one direction: pushing in, pressing down, lifting up or rotating a control",
    },
    "grasp": {
        "name": "Pick-and-place specialist",
        "simple": "picks up a puck, block, ball, nut, peg, hammer or stick and places, inserts, dunks or uses it at a target",
        "abstract": "grasps an object or tool, lifts and carries it, and releases, fits or applies it at a goal location",
    },
    "push": {
        "name": "Push/slide/reach specialist",
        "simple": "moves the gripper to a goal point, or pushes, slides, sweeps or kicks a puck, plate, mug, block or ball to a target",
        "abstract": "relocates the end effector or drives an object across the table surface by contact without lifting it",
    },
}
# The pool's routing default (``make_router(None, pool)``), chosen on the dev half: MiniLM over the
# descriptions and the specialists' trained instructions, max similarity, plus description and template
# similarity; an instruction no example comes within cosine 0.8 of (novel: a task no specialist was
# shown) weighs the description by 2 (docs/results/routing-novelty-dev.json). Training writes it, so a
# rebuild never silently changes the default router; the comment is written above it.
# Issue 22 added the instruction's preparation (fillers and polite frames removed, spelling corrected
# towards the pool's vocabulary, real words at a boost of 10) and 2 x the best word coverage
# (docs/results/routing-robust.md, chosen on the dev halves of the catalogue and the blind set).
ROUTING: dict[str, Any] = {"router": "embedding", "descriptions": "all",
                           "options": {"description_weight": 1.0, "template_weight": 1.0, "template_min_df": 5,
                                       "novelty_threshold": 0.8, "novel_description_weight": 2.0,
                                       "normalize": True, "spelling": 2, "spelling_real_words": 10.0,
                                       "lexical_weight": 2.0}}
ROUTING_COMMENT = ("# Chosen on the dev half (README): MiniLM over descriptions and trained instructions, plus 1.0 x "
                   "description and 1.0 x template similarity, template words used by >= 5 examples; an instruction "
                   "no example comes within cosine 0.8 of weighs the description by 2. Issue 22 "
                   "(docs/results/routing-robust.md): fillers and polite frames removed, spelling corrected towards "
                   "the pool's vocabulary (real words at a boost of 10), 2 x the best word coverage added.")
# Calibrated abstention of the shipped pool, as `moira calibrate --pool metaworld [--router prompt]`
# computed it. The thresholds depend only on the examples and descriptions training writes (from the
# catalogue) and on the catalogue's dev rephrasings, so a rebuild keeps them; rerun `moira calibrate`
# on the rebuilt pool after changing the catalogue, the descriptions or ROUTING, and copy its records here.
_CALIBRATION_SOURCES = ["46 example instructions, each with its own task hidden", "50 metaworld rephrasings (dev half)",
                        "46 of them again with their own task hidden"]
CALIBRATION: list[dict[str, Any]] = [
    {"router": "embedding/all+d1+t1+m5+n0.8d2", "model": "st:all-MiniLM-L6-v2", "score_threshold": 1.6598,
     "alpha": 0.05, "n": 142, "sources": list(_CALIBRATION_SOURCES)},
    {"router": "prompt/channel/simple+x6", "model": "SmolLM2-135M-Instruct", "score_threshold": 0.9105, "alpha": 0.05,
     "n": 142, "sources": list(_CALIBRATION_SOURCES)},
    {"router": "embedding/all+d1+t1+m5", "model": "st:all-MiniLM-L6-v2", "score_threshold": 1.6598, "alpha": 0.05,
     "n": 142, "sources": list(_CALIBRATION_SOURCES)},
    # Issue 22's default, calibrated by style (moira.routers.calibration) with the blind set's dev half.
    {"router": "embedding/all+f+s2r10+d1+t1+w2+m5+n0.8d2", "model": "st:all-MiniLM-L6-v2", "score_threshold": 1.9536,
     "alpha": 0.05, "n": 342, "sources": [
         *_CALIBRATION_SOURCES, "200 routing-dev rows (dev half: 50 plain, 50 spoken, 50 noisy, 25 verbose, 25 terse)",
         "thresholds by group: pooled 2.1463 (n 142), plain 2.3338 (n 100), spoken 2.1757 (n 50), noisy 2.1769 (n 50), "
         "verbose 1.9536 (n 25), terse 2.5098 (n 25)"]},
]
# Decisions whose top probability is below this abstain to the generalist; 0: never by default.
CONFIDENCE_THRESHOLD = 0.0
GENERALIST_DESCRIPTIONS = {
    "name": "Joint generalist",
    "simple": "does any Meta-World tabletop task: opening, pressing, pulling, picking, placing, pushing, sliding and reaching",
    "abstract": "a single policy tuned on every skill at once, used when no specialist clearly fits the instruction",
}


# The text-noise default (TrainConfig.text_noise); a rebuild command names --text-noise only when it differs.
TEXT_NOISE_DEFAULT = 0.04


@dataclass(frozen=True)
class TrainConfig:
    """Everything `moira train metaworld` needs; the seed rebuilds every artefact."""

    # A LeRobot dataset recorded by `moira data record metaworld`.
    dataset: str | Path
    # Output pool folder (pool.yaml, backbone.safetensors, adapters/<id>/).
    out: str | Path
    # Seeds parameter init, batch order and everything else.
    seed: int = 0
    # Backbone: demonstrations per task, optimisation steps (thin on purpose: a weak generalist).
    backbone_demos_per_task: int = 1
    backbone_steps: int = 800
    backbone_lr: float = 1e-3
    # Whether the backbone may see held-out tasks (False: held-out tasks are seen by nothing).
    backbone_sees_held_out: bool = False
    # Every adapter (each specialist and the joint one) gets exactly this many steps.
    adapter_steps: int = 2000
    adapter_lr: float = 3e-3
    # Demonstrations per task for adapters (None: all recorded).
    adapter_demos_per_task: int | None = None
    # LoRA rank and alpha (alpha / rank scales the update).
    lora_rank: int = 16
    lora_alpha: int = 32
    batch_size: int = 256
    # Std of Gaussian noise added per dimension to the (unit-norm) instruction embedding in training,
    # then renormalised: a rephrasing moves the MiniLM embedding by ~0.6 in L2, and without this
    # the policy treats an unseen wording as an unknown task. 0 disables it. The value is chosen on
    # training seed 0, evaluation seed 1000 and the dev half of the rephrasings
    # (scripts/select_metaworld_noise.sh, docs/metaworld/noise-selection.json).
    text_noise: float = TEXT_NOISE_DEFAULT
    # Backbone sizes (horizon = action-chunk length).
    model: MetaWorldMLPConfig = field(default_factory=MetaWorldMLPConfig)
    # Held-out tasks (None: the catalogue's, as the shipped pool). Trained by nothing.
    held_out: tuple[str, ...] | None = None
    # Extra joint adapters, keys of BASELINE_IDS ("compute", "params"); () for the shipped pool.
    baselines: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.text_noise >= 0:
            raise InputError(f"TrainConfig.text_noise must be >= 0, got {self.text_noise}")
        bad = [b for b in self.baselines if b not in BASELINE_IDS]
        if bad:
            raise InputError(f"TrainConfig.baselines: unknown {bad}; known: {sorted(BASELINE_IDS)}")
        for k in ("backbone_demos_per_task", "backbone_steps", "adapter_steps", "lora_rank", "lora_alpha", "batch_size"):
            if getattr(self, k) < 1:
                raise InputError(f"TrainConfig.{k} must be >= 1, got {getattr(self, k)}")


def demos_by_task(dataset: str | Path) -> dict[str, list[Episode]]:
    """A recorded dataset's episodes grouped by Meta-World env name."""
    from moira.tasks.metaworld import metaworld_tasks

    data = read_lerobot(dataset)
    env_of = {t.instruction: t.id for t in metaworld_tasks()}
    env_of.update(data.info.get("moira", {}).get("env_of_task", {}))
    out: dict[str, list[Episode]] = {}
    for ep in data.episodes():
        if ep.task not in env_of:
            raise ConfigError(f"{dataset}: task string {ep.task!r} is not a Meta-World catalogue instruction")
        out.setdefault(env_of[ep.task], []).append(ep)
    return out


@dataclass
class Samples:
    """Training pairs: state, instruction row, target chunk (padded by repeating the last action)."""

    states: torch.Tensor  # (N, S)
    text_rows: torch.Tensor  # (N,) index into texts
    texts: torch.Tensor  # (T, D)
    targets: torch.Tensor  # (N, H, A)

    def __len__(self) -> int:
        return len(self.states)


def make_samples(episodes: Sequence[Episode], horizon: int, text: TextCache) -> Samples:
    """Every step of every episode → (state, instruction, next ``horizon`` actions)."""
    if not episodes:
        raise ConfigError("no episodes to train on")
    names = list(dict.fromkeys(e.task for e in episodes))
    row_of = {t: i for i, t in enumerate(names)}
    S, R, Y = [], [], []
    for e in episodes:
        T = len(e.actions)
        idx = np.minimum(np.arange(T)[:, None] + np.arange(horizon)[None, :], T - 1)
        S.append(e.states)
        Y.append(e.actions[idx])
        R.append(np.full(T, row_of[e.task]))
    return Samples(
        torch.as_tensor(np.concatenate(S)), torch.as_tensor(np.concatenate(R)),
        torch.as_tensor(text(names)), torch.as_tensor(np.concatenate(Y)),
    )


def _batch(samples: Samples, batch_size: int, g: torch.Generator, text_noise: float
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(states, text embeddings, target chunks) of ``batch_size`` rows drawn with replacement."""
    i = torch.randint(0, len(samples), (batch_size,), generator=g)
    text = samples.texts[samples.text_rows[i]]
    if text_noise > 0:
        text = torch.nn.functional.normalize(text + text_noise * torch.randn(text.shape, generator=g), dim=-1)
    return samples.states[i], text, samples.targets[i]


def fit(model: nn.Module, samples: Samples, steps: int, lr: float, batch_size: int, seed: int,
        progress: Any = None, job: Any = None, text_noise: float = 0.0, replay: Samples | None = None,
        penalty: Callable[[], torch.Tensor] | None = None, on_step: Callable[[int], None] | None = None) -> float:
    """Minimise the chunk MSE with AdamW and a cosine schedule; returns the last 100 steps' mean loss.

    The lifelong baselines (``moira.train.lifelong``) use the hooks; unused, they draw no random
    numbers, so the shipped pool still rebuilds byte for byte:

    Args:
        replay: a memory of earlier tasks' samples; each step draws ``batch_size`` of them as well and
            the loss is the MSE over the merged batch (experience replay as LIBERO's ER: one replay
            batch the size of the current one).
        penalty: a term added to every step's loss (EWC's quadratic penalty).
        on_step: called with the number of steps done after each step (checkpoints).
    """
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=lr * 0.05)
    g = torch.Generator().manual_seed(seed)
    model.train()
    losses = []
    for step in range(steps):
        state, text, target = _batch(samples, batch_size, g, text_noise)
        if replay is not None:
            rs, rt, ry = _batch(replay, batch_size, g, text_noise)
            state, text, target = torch.cat([state, rs]), torch.cat([text, rt]), torch.cat([target, ry])
        pred = model(state=state, text=text)
        loss = torch.mean((pred - target) ** 2)
        if penalty is not None:
            loss = loss + penalty()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if progress is not None and step % 50 == 49:
            progress.update(job, advance=50, loss=f"{np.mean(losses[-50:]):.4f}")
        if on_step is not None:
            on_step(step + 1)
    model.eval()
    return float(np.mean(losses[-100:]))


def lora_config(rank: int, alpha: int):
    """The PEFT LoRA config every Meta-World adapter uses."""
    from peft import LoraConfig

    return LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=list(LORA_TARGETS), bias="none")


def fit_adapter(backbone: MetaWorldMLP, samples: Samples, cfg: TrainConfig, seed: int, out_dir: Path,
                progress: Any = None, job: Any = None) -> float:
    """Fit one LoRA adapter on a frozen copy of ``backbone`` and save it in PEFT's format."""
    from peft import get_peft_model

    torch.manual_seed(seed)
    model = get_peft_model(copy.deepcopy(backbone), lora_config(cfg.lora_rank, cfg.lora_alpha))
    loss = fit(model, samples, cfg.adapter_steps, cfg.adapter_lr, cfg.batch_size, seed, progress, job, cfg.text_noise)
    save_adapter(model, out_dir)
    return loss


def save_adapter(model: nn.Module, out_dir: Path) -> Path:
    """Write a PEFT model's adapter to ``out_dir`` (replaced) as a stable, clean PEFT folder."""
    if out_dir.exists():
        shutil.rmtree(out_dir)
    model.save_pretrained(str(out_dir))
    (out_dir / "README.md").unlink(missing_ok=True)  # PEFT's model-card template: noise in package data
    _sort_target_modules(out_dir / "adapter_config.json")
    return out_dir


def _sort_target_modules(path: Path) -> None:
    """PEFT keeps ``target_modules`` as a set and writes it in hash order, which changes with
    ``PYTHONHASHSEED`` from run to run; sorted, a rebuild writes the same adapter_config.json bytes."""
    config = json.loads(path.read_text(encoding="utf-8"))
    if isinstance(config.get("target_modules"), list):
        config["target_modules"] = sorted(config["target_modules"])
    path.write_text(json.dumps(config, indent=2, sort_keys=True), encoding="utf-8")  # PEFT's own layout


def train_pool(cfg: TrainConfig, encoder: Any = None, progress: bool = True, console: Any = None) -> Path:
    """Train backbone + adapters from ``cfg.dataset`` and write a complete pool folder at ``cfg.out``.

    Args:
        cfg: the recipe.
        encoder: the frozen text encoder (default: the bundled MiniLM).
        progress: show rich progress bars.

    Returns:
        The pool folder (load it with ``moira.experts.load_pool``).
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from moira.tasks.metaworld import families, held_out_tasks, task_by_id

    # One intra-op thread: the batches are small, and on a shared machine extra threads only spin.
    torch.set_num_threads(1)
    demos = demos_by_task(cfg.dataset)  # first: a wrong dataset path fails before any model loads
    if encoder is None:
        from moira.encoders import default_encoder

        encoder = default_encoder()
    if encoder.dim != cfg.model.text_dim:
        raise ConfigError(f"the text encoder gives {encoder.dim}-D embeddings but the model expects text_dim={cfg.model.text_dim}")
    text = TextCache(encoder)
    fams, held = families(), held_out_tasks()
    if cfg.held_out is not None:
        fam_of = {t: f for f, ts in fams.items() for t in ts}
        unknown = [t for t in cfg.held_out if t not in fam_of]
        if unknown:
            raise InputError(f"TrainConfig.held_out: unknown task(s) {unknown}")
        held = {f: [t for t in ts if t in cfg.held_out] for f, ts in fams.items()}
    held_all = {t for ts in held.values() for t in ts}
    catalogue = task_by_id()
    trained = {f: [t for t in ts if t not in held_all and t in demos] for f, ts in fams.items()}
    missing = sorted(t for ts in fams.values() for t in ts if t not in held_all and t not in demos)
    empty = [f for f, ts in trained.items() if not ts]
    if empty:
        raise ConfigError(
            f"{cfg.dataset}: no demonstrations of any trained task of famil{'y' if len(empty) == 1 else 'ies'} {empty}; "
            "record every task (`moira data record metaworld`), or at least one trained task per family"
        )
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    net = MetaWorldMLP(cfg.model)
    bb_tasks = [t for t in demos if cfg.backbone_sees_held_out or t not in held_all]
    bb_eps = [e for t in bb_tasks for e in demos[t][: cfg.backbone_demos_per_task]]
    all_states = np.concatenate([e.states for t in bb_tasks for e in demos[t]])
    net.set_normalisation(all_states.mean(0), all_states.std(0))
    n_ad = cfg.adapter_demos_per_task

    def ad_eps(tasks: Sequence[str]) -> list[Episode]:
        return [e for t in tasks for e in (demos[t][:n_ad] if n_ad else demos[t])]

    n_fam = len(fams)
    extra = {b: (n_fam * cfg.adapter_steps if b == "compute" else cfg.adapter_steps,
                 n_fam * cfg.lora_rank if b == "params" else cfg.lora_rank) for b in cfg.baselines}
    jobs = ([("backbone", cfg.backbone_steps)] + [(f, cfg.adapter_steps) for f in fams] + [("joint", cfg.adapter_steps)]
            + [(f"joint-{b}", steps) for b, (steps, _) in extra.items()])
    losses: dict[str, float] = {}
    with Progress(TextColumn("[bold]train[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn(), disable=not progress, console=console) as bar:
        ids = {name: bar.add_task(name, total=steps, loss="-") for name, steps in jobs}
        losses["backbone"] = fit(net, make_samples(bb_eps, cfg.model.horizon, text), cfg.backbone_steps,
                                 cfg.backbone_lr, cfg.batch_size, cfg.seed, bar, ids["backbone"], cfg.text_noise)
        for p in net.parameters():
            p.requires_grad_(False)
        save_backbone(net, out / "backbone.safetensors")
        for k, f in enumerate(fams):
            losses[f] = fit_adapter(net, make_samples(ad_eps(trained[f]), cfg.model.horizon, text), cfg,
                                    cfg.seed + 1 + k, out / "adapters" / f"mw_{f}", bar, ids[f])
        union = [t for f in fams for t in trained[f]]
        union_samples = make_samples(ad_eps(union), cfg.model.horizon, text)
        losses["joint"] = fit_adapter(net, union_samples, cfg, cfg.seed + 100, out / "adapters" / GENERALIST_ID,
                                      bar, ids["joint"])
        for b, (steps, rank) in extra.items():
            bcfg = replace(cfg, adapter_steps=steps, lora_rank=rank, lora_alpha=rank * cfg.lora_alpha // cfg.lora_rank)
            losses[f"joint-{b}"] = fit_adapter(net, union_samples, bcfg, cfg.seed + 100, out / "adapters" / BASELINE_IDS[b],
                                               bar, ids[f"joint-{b}"])

    experts = []
    for k, f in enumerate(fams):
        d = DESCRIPTIONS.get(f, {"name": f"{f} specialist", "simple": f, "abstract": f})
        path = out / "adapters" / f"mw_{f}"
        experts.append({
            "id": f"mw_{f}", "name": d["name"],
            "descriptions": {"simple": d["simple"], "abstract": d["abstract"]},
            "examples": [{"instruction": catalogue[t].instruction, "task": t} for t in trained[f]],
            "tasks": trained[f], "held_out_tasks": held[f],
            "adapter": {"path": f"adapters/mw_{f}", "format": "peft", "sha256": sha256_file(path / "adapter_model.safetensors")},
            "tags": ["specialist", f],
            "meta": {"seed": cfg.seed + 1 + k, "steps": cfg.adapter_steps, "final_loss": round(losses[f], 6),
                     "episodes": len(ad_eps(trained[f]))},
        })
    gpath = out / "adapters" / GENERALIST_ID
    experts.append({
        "id": GENERALIST_ID, "name": GENERALIST_DESCRIPTIONS["name"],
        "descriptions": {"simple": GENERALIST_DESCRIPTIONS["simple"], "abstract": GENERALIST_DESCRIPTIONS["abstract"]},
        "tasks": [], "held_out_tasks": [],
        "adapter": {"path": f"adapters/{GENERALIST_ID}", "format": "peft", "sha256": sha256_file(gpath / "adapter_model.safetensors")},
        "tags": ["generalist"],
        "meta": {"seed": cfg.seed + 100, "steps": cfg.adapter_steps, "final_loss": round(losses["joint"], 6),
                 "trained_tasks": [t for f in fams for t in trained[f]], "episodes": len(ad_eps(union))},
    })
    for b, (steps, rank) in extra.items():
        bid = BASELINE_IDS[b]
        experts.append({
            "id": bid, "name": f"Joint generalist, {'compute' if b == 'compute' else 'parameter'}-matched",
            "descriptions": {"simple": GENERALIST_DESCRIPTIONS["simple"], "abstract": GENERALIST_DESCRIPTIONS["abstract"]},
            "tasks": [], "held_out_tasks": [],
            "adapter": {"path": f"adapters/{bid}", "format": "peft", "sha256": sha256_file(out / "adapters" / bid / "adapter_model.safetensors")},
            "tags": ["generalist", "baseline"],
            "meta": {"seed": cfg.seed + 100, "steps": steps, "lora_rank": rank, "final_loss": round(losses[f"joint-{b}"], 6),
                     "trained_tasks": union, "episodes": len(ad_eps(union))},
        })
    if cfg.baselines:
        # Expected training samples drawn from each task's demonstrations (steps x batch x the
        # task's share of the adapter's frames): the per-task sample budget of every method.
        frames = {t: sum(len(e.actions) for e in ad_eps([t])) for t in union}
        bb_frames = {t: sum(len(e.actions) for e in demos[t][: cfg.backbone_demos_per_task]) for t in bb_tasks}
        for e in experts:
            ts = e["tasks"] or e["meta"]["trained_tasks"]
            tot = sum(frames[t] for t in ts)
            e["meta"]["samples_per_task"] = {t: round(e["meta"]["steps"] * cfg.batch_size * frames[t] / tot, 1) for t in ts}
        tot = sum(bb_frames.values())
        backbone_budget = {t: round(cfg.backbone_steps * cfg.batch_size * n / tot, 1) for t, n in bb_frames.items()}
    cfg_dict = asdict(cfg)
    cfg_dict["dataset"], cfg_dict["out"] = str(cfg.dataset), str(cfg.out)
    # Options added after the shipped pool are written only when set, so its rebuild stays byte-identical.
    for k in ("held_out", "baselines"):
        if not cfg_dict[k]:
            cfg_dict.pop(k)
        else:
            cfg_dict[k] = list(cfg_dict[k])
    manifest = {
        "name": "metaworld",
        "description": "Meta-World v3: four skill-family LoRA specialists and a joint generalist on one language-conditioned MLP backbone",
        "backbone": {"kind": "metaworld-mlp", "path": "backbone.safetensors", "sha256": sha256_file(out / "backbone.safetensors"),
                     "config": asdict(cfg.model)},
        "fallback": GENERALIST_ID,
        "routing": dict(ROUTING),
        "confidence_threshold": CONFIDENCE_THRESHOLD,
        "calibration": [dict(c) for c in CALIBRATION],
        "experts": experts,
        "meta": {"train_config": cfg_dict, "backbone_loss": round(losses["backbone"], 6),
                 "backbone_tasks": bb_tasks, "missing_tasks": missing,
                 **({"backbone_samples_per_task": backbone_budget} if cfg.baselines else {}),
                 "rebuild": f"moira train metaworld --dataset {cfg.dataset} --record-episodes "
                            f"{max(len(v) for v in demos.values())} --out {cfg.out} --seed {cfg.seed} "
                            + (f"--held-out {','.join(cfg.held_out)} " if cfg.held_out is not None else "")
                            + (f"--baselines {','.join(cfg.baselines)} " if cfg.baselines else "")
                            + (f"--text-noise {cfg.text_noise:g} " if cfg.text_noise != TEXT_NOISE_DEFAULT else "")
                            +                             f"(records the demonstrations with `moira data record metaworld --seed {cfg.seed}` first "
                            "when the dataset folder does not exist)",
                 "dataset_info": {k: v for k, v in read_lerobot(cfg.dataset).info.get("moira", {}).items() if k != "env_of_task"}},
    }
    text = yaml.safe_dump(manifest, sort_keys=False, width=120)
    from moira.routers.calibration import CALIBRATION_COMMENT

    text = text.replace("\nrouting:\n", f"\n{ROUTING_COMMENT}\nrouting:\n", 1)
    (out / "pool.yaml").write_text(text.replace("\ncalibration:\n", f"\n{CALIBRATION_COMMENT}\ncalibration:\n", 1))
    from moira.experts import load_pool

    load_pool(out)  # validate what we wrote
    (out / "train_log.json").write_text(json.dumps({"losses": losses}, indent=2))
    return out
