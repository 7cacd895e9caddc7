"""Training for the lifelong experiment: one skill family per stage, on a backbone that saw only the first.

Every method fine-tunes LoRA adapters of the same rank on the same frozen backbone with the same
recipe (``moira.train.metaworld.fit``: AdamW, cosine schedule, text noise) and the same step budget
per stage; they differ only in what they train on and what they keep:

* **SeqL** — one adapter, fine-tuned on each new family in turn;
* **ER** — the same, each step also drawing a replay batch (the size of the current one, as
  LIBERO's ER merges one memory batch with each current batch) from a memory of
  ``er_memories`` samples per earlier family (LIBERO's ``n_memories``);
* **EWC** — the same with online EWC on the adapter (Schwarz et al., 2018, "Progress & Compress";
  LIBERO's ``EWC``): after each stage the empirical Fisher ``F_k = mean over batches of g**2`` (g the
  gradient of the batch's chunk MSE) is folded into ``F <- gamma F + F_k`` and the anchor set to the
  stage's parameters; each later step adds ``lambda * sum F (theta - anchor)**2``;
* **MTL** — a fresh adapter per stage, trained on the union of every family so far with
  ``stage * steps`` steps (the same steps per family as the others: the compute grows each stage);
* **MoIRA** — a fresh adapter per stage on that family alone; the old ones are never touched.

Each stage saves ``checkpoints`` snapshots: the state before its first step (e = 0) and after
``round(e * steps / (checkpoints - 1))`` steps; a method continues from its best one (LIBERO reloads
the best checkpoint before the next task).

Usage::

    backbone = pretrain_backbone(first_family_episodes, cfg, text, seed)
    learner = Learner.fresh(backbone, cfg)
    stats = learner.train_stage(samples, cfg, seed, out_dirs)     # E checkpoint folders written
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from moira.data.lerobot import Episode
from moira.errors import InputError
from moira.policies.metaworld_mlp import MetaWorldMLP, MetaWorldMLPConfig, TextCache
from moira.train.metaworld import TEXT_NOISE_DEFAULT, Samples, fit, lora_config, make_samples, save_adapter

__all__ = ["METHODS", "LifelongTrainConfig", "Learner", "StageStats", "ewc_fisher", "memory", "pretrain_backbone"]

#: The methods, in report order (the oracle-routed row shares MoIRA's adapters).
METHODS = ("SeqL", "ER", "EWC", "MTL", "MoIRA")


@dataclass(frozen=True)
class LifelongTrainConfig:
    """The recipe every method shares."""

    # Adapter steps per stage (MTL: this times the stage number).
    steps: int = 500
    # AdamW learning rate of every adapter (the shipped pool's).
    lr: float = 3e-3
    batch_size: int = 256
    # LoRA rank and alpha of every adapter (the shipped pool's).
    lora_rank: int = 16
    lora_alpha: int = 32
    # Noise on the instruction embedding in training (the shipped pool's default).
    text_noise: float = TEXT_NOISE_DEFAULT
    # Snapshots per stage, the zero-shot one (e = 0) included; LIBERO uses 11.
    checkpoints: int = 5
    # ER: memory samples kept per earlier family (LIBERO's n_memories = 1000 per earlier task).
    er_memories: int = 1000
    # EWC: penalty weight and online decay of the Fisher (LIBERO's gamma 0.9), batches per Fisher.
    ewc_lambda: float = 5e4
    ewc_gamma: float = 0.9
    fisher_batches: int = 20
    # Backbone pretraining on the first family's demonstrations only (the shipped recipe's 800 steps).
    backbone_steps: int = 800
    backbone_lr: float = 1e-3
    model: MetaWorldMLPConfig = MetaWorldMLPConfig()

    def __post_init__(self) -> None:
        for k in ("steps", "batch_size", "lora_rank", "lora_alpha", "er_memories", "fisher_batches", "backbone_steps"):
            if getattr(self, k) < 1:
                raise InputError(f"LifelongTrainConfig.{k} must be >= 1, got {getattr(self, k)}")
        if self.checkpoints < 2:
            raise InputError(f"LifelongTrainConfig.checkpoints must be >= 2 (the zero-shot one and the last), "
                             f"got {self.checkpoints}")
        if not (self.ewc_lambda >= 0 and 0 <= self.ewc_gamma <= 1):
            raise InputError(f"need ewc_lambda >= 0 and 0 <= ewc_gamma <= 1, got {self.ewc_lambda}, {self.ewc_gamma}")

    def checkpoint_steps(self, steps: int) -> list[int]:
        """The step counts of the snapshots of a stage of ``steps`` steps (0 first, ``steps`` last)."""
        E = self.checkpoints
        return [round(e * steps / (E - 1)) for e in range(E)]


@dataclass(frozen=True)
class StageStats:
    """What one method's stage cost."""

    # Optimiser steps, and the samples they processed (ER's merged batches count twice).
    steps: int
    samples: int
    # Process CPU seconds and wall seconds of the training (Fisher estimates included).
    cpu_s: float
    wall_s: float
    # Mean chunk MSE over the last 100 steps (penalty included for EWC).
    final_loss: float


def pretrain_backbone(episodes: Sequence[Episode], cfg: LifelongTrainConfig, text: TextCache, seed: int) -> MetaWorldMLP:
    """The thin backbone: pretrained on the given episodes (the first stage's family) only; frozen.

    Its state normalisation is that family's too: nothing of a later stage reaches it.
    """
    torch.manual_seed(seed)
    np.random.seed(seed)
    net = MetaWorldMLP(cfg.model)
    states = np.concatenate([e.states for e in episodes])
    net.set_normalisation(states.mean(0), states.std(0))
    fit(net, make_samples(episodes, cfg.model.horizon, text), cfg.backbone_steps, cfg.backbone_lr, cfg.batch_size, seed,
        text_noise=cfg.text_noise)
    for p in net.parameters():
        p.requires_grad_(False)
    net.eval()
    return net


def memory(samples: Samples, groups: Sequence[np.ndarray], per_group: int, seed: int) -> Samples:
    """A replay memory: ``per_group`` rows of each group (all of a smaller one), drawn without replacement."""
    rng = np.random.default_rng(seed)
    keep = np.concatenate([g if len(g) <= per_group else np.sort(rng.choice(g, per_group, replace=False)) for g in groups])
    idx = torch.as_tensor(keep)
    return Samples(samples.states[idx], samples.text_rows[idx], samples.texts, samples.targets[idx])


def ewc_fisher(model: nn.Module, samples: Samples, cfg: LifelongTrainConfig, seed: int) -> dict[str, torch.Tensor]:
    """The empirical Fisher of the trainable parameters: mean over ``fisher_batches`` batches of the
    squared gradient of the batch's chunk MSE (as LIBERO's EWC estimates it)."""
    from moira.train.metaworld import _batch

    g = torch.Generator().manual_seed(seed)
    params = {n: p for n, p in model.named_parameters() if p.requires_grad}
    out = {n: torch.zeros_like(p) for n, p in params.items()}
    model.eval()
    for _ in range(cfg.fisher_batches):
        state, text, target = _batch(samples, cfg.batch_size, g, 0.0)
        model.zero_grad(set_to_none=True)
        torch.mean((model(state=state, text=text) - target) ** 2).backward()
        for n, p in params.items():
            out[n] += p.grad.detach() ** 2 / cfg.fisher_batches
    model.zero_grad(set_to_none=True)
    return out


class Learner:
    """One method's adapter across stages: its PEFT model, its snapshots, EWC's Fisher and anchor."""

    def __init__(self, model: nn.Module):
        self.model = model
        self.fisher: dict[str, torch.Tensor] | None = None
        self.anchor: dict[str, torch.Tensor] | None = None
        self.snapshots: list[dict[str, torch.Tensor]] = []

    @classmethod
    def fresh(cls, backbone: MetaWorldMLP, cfg: LifelongTrainConfig, seed: int) -> Learner:
        """A new LoRA adapter on a copy of ``backbone`` (PEFT's init: B = 0, so it starts as the backbone)."""
        from peft import get_peft_model

        torch.manual_seed(seed)
        return cls(get_peft_model(copy.deepcopy(backbone), lora_config(cfg.lora_rank, cfg.lora_alpha)))

    def copy(self) -> Learner:
        """An independent learner in the same state (methods share stage 1, then part)."""
        other = Learner(copy.deepcopy(self.model))
        other.fisher = None if self.fisher is None else {k: v.clone() for k, v in self.fisher.items()}
        other.anchor = None if self.anchor is None else {k: v.clone() for k, v in self.anchor.items()}
        other.snapshots = list(self.snapshots)  # never written in place: restore copies out of them
        return other

    def _state(self) -> dict[str, torch.Tensor]:
        return {n: p.detach().clone() for n, p in self.model.named_parameters() if p.requires_grad}

    def restore(self, e: int) -> None:
        """Continue from snapshot ``e`` of the last stage (its best checkpoint)."""
        with torch.no_grad():
            for n, p in self.model.named_parameters():
                if n in self.snapshots[e]:
                    p.copy_(self.snapshots[e][n])

    def train_stage(self, samples: Samples, cfg: LifelongTrainConfig, seed: int, out_dirs: Sequence[Path],
                    steps: int | None = None, replay: Samples | None = None, ewc: bool = False) -> StageStats:
        """Train one stage, writing snapshot e to ``out_dirs[e]`` (a PEFT folder) for e = 0 .. E-1."""
        steps = cfg.steps if steps is None else steps
        marks = cfg.checkpoint_steps(steps)
        if len(out_dirs) != len(marks):
            raise InputError(f"need {len(marks)} checkpoint folders, got {len(out_dirs)}")
        self.snapshots = []

        def snap(done: int) -> None:
            while len(self.snapshots) < len(marks) and marks[len(self.snapshots)] == done:
                save_adapter(self.model, Path(out_dirs[len(self.snapshots)]))
                self.snapshots.append(self._state())

        penalty = None
        if ewc and self.fisher is not None and cfg.ewc_lambda > 0:
            params = {n: p for n, p in self.model.named_parameters() if p.requires_grad}
            fisher, anchor, lam = self.fisher, self.anchor, cfg.ewc_lambda

            def penalty() -> torch.Tensor:
                return lam * sum(torch.sum(fisher[n] * (p - anchor[n]) ** 2) for n, p in params.items())

        c0, w0 = time.process_time(), time.perf_counter()
        snap(0)
        loss = fit(self.model, samples, steps, cfg.lr, cfg.batch_size, seed, text_noise=cfg.text_noise, replay=replay,
                   penalty=penalty, on_step=snap)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        per_step = cfg.batch_size * (2 if replay is not None else 1)
        return StageStats(steps, steps * per_step, cpu, wall, loss)

    def end_stage_ewc(self, samples: Samples, cfg: LifelongTrainConfig, seed: int) -> tuple[float, int]:
        """Fold this stage's Fisher (at the current, best-checkpoint parameters) into the online
        estimate and re-anchor; (CPU seconds, samples) it cost."""
        c0 = time.process_time()
        f = ewc_fisher(self.model, samples, cfg, seed)
        self.fisher = f if self.fisher is None else {n: cfg.ewc_gamma * self.fisher[n] + f[n] for n in f}
        self.anchor = self._state()
        return time.process_time() - c0, cfg.fisher_batches * cfg.batch_size
