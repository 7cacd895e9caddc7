"""Small LeRobot experts built on the CPU in seconds, for tests, the example pool and device checks.

Nothing is downloaded: the policy is a randomly initialised ACT built from its config, on
state-only Meta-World features (the 39-D observation feeds both ACT's robot-state and
environment-state tokens, since ACT needs an environment state or an image), with the
normalisation statistics of a LeRobot dataset recorded by ``moira data record metaworld``; its
LoRA adapters are trained for a few steps with PEFT on that dataset's episodes, the way
``lerobot-train --peft.method_type=LORA`` wraps a policy (``wrap_with_peft``).

Usage::

    base = tiny_act_policy("data/mw", "experts/act-base")
    push = train_lora_adapter(base, "data/mw", "experts/act-push", tasks=["push-v3"], steps=30)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from moira.policies.lerobot import import_lerobot

STATE_FEATURE = "observation.state"
ENV_FEATURE = "observation.environment_state"
#: The pool's ``policy.inputs`` for these policies: the Meta-World observation feeds both features.
METAWORLD_INPUTS = {ENV_FEATURE: "observation/state"}
#: LoRA targets of ACT that run as plain ``nn.Linear`` calls (not the attention's fused out_proj).
ACT_LORA_TARGETS = ("linear1", "linear2", "action_head", "encoder_env_state_input_proj")
#: LoRA targets of the diffusion policy's U-Net: the FiLM conditioning and timestep-embedding layers.
DIFFUSION_LORA_TARGETS = ("cond_encoder.1", "diffusion_step_encoder.1", "diffusion_step_encoder.3")
LORA_TARGETS = {"act": ACT_LORA_TARGETS, "diffusion": DIFFUSION_LORA_TARGETS}


def _stats(dataset: str | Path) -> dict[str, dict[str, np.ndarray]]:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/moira", root=str(dataset))
    s = meta.stats
    return {STATE_FEATURE: s["observation.state"], ENV_FEATURE: s["observation.state"], "action": s["action"]}


def tiny_act_policy(dataset: str | Path, out: str | Path, chunk_size: int = 4, dim_model: int = 32, seed: int = 0) -> Path:
    """Write a randomly initialised small ACT policy folder (policy + processors) for ``dataset``.

    Args:
        dataset: a LeRobot dataset with 39-D ``observation.state`` and 4-D ``action`` (Meta-World).
        out: the policy folder to write.
        chunk_size: H, the action-chunk length.
        dim_model: ACT's transformer width.
        seed: torch seed of the initialisation.
    """
    import_lerobot()
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    torch.manual_seed(seed)
    cfg = ACTConfig(
        device="cpu", chunk_size=chunk_size, n_action_steps=chunk_size, dim_model=dim_model, n_heads=2,
        dim_feedforward=2 * dim_model, n_encoder_layers=1, n_decoder_layers=1, use_vae=False, latent_dim=8,
    )
    _state_features(cfg)
    return _save(ACTPolicy(cfg), cfg, dataset, out)


def _save(policy, cfg, dataset: str | Path, out: str | Path) -> Path:
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(cfg, dataset_stats=_stats(dataset))
    out = Path(out)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def _state_features(cfg) -> None:
    from lerobot.configs.types import FeatureType, PolicyFeature

    cfg.input_features = {STATE_FEATURE: PolicyFeature(FeatureType.STATE, (39,)),
                          ENV_FEATURE: PolicyFeature(FeatureType.ENV, (39,))}
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}


def tiny_diffusion_policy(dataset: str | Path, out: str | Path, horizon: int = 8, n_action_steps: int = 4,
                          seed: int = 0) -> Path:
    """Write a randomly initialised small diffusion policy folder (one observation step, DDIM, 4 denoising steps).

    ``predict_action_chunk`` returns ``n_action_steps`` actions; DDIM (eta 0) makes a call a function of
    its initial noise, so a test can compare two implementations under the same noise.
    """
    import_lerobot()
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    torch.manual_seed(seed)
    cfg = DiffusionConfig(
        device="cpu", n_obs_steps=1, horizon=horizon, n_action_steps=n_action_steps, drop_n_last_frames=0,
        down_dims=(32, 64), kernel_size=3, n_groups=4, diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM", num_train_timesteps=20, num_inference_steps=4,
    )
    _state_features(cfg)
    return _save(DiffusionPolicy(cfg), cfg, dataset, out)


def _training_batches(dataset: str | Path, tasks: Sequence[str] | None, horizon: int,
                      obs_steps: int | None = None) -> dict[str, torch.Tensor]:
    from moira.data.lerobot import read_lerobot

    states, chunks, pads, texts = [], [], [], []
    for ep in read_lerobot(dataset).episodes():
        if tasks and ep.task not in tasks:
            continue
        n = len(ep.actions)
        for t in range(n):
            idx = np.arange(t, t + horizon)
            pad = idx >= n
            states.append(ep.states[t])
            chunks.append(ep.actions[np.minimum(idx, n - 1)])
            pads.append(pad)
            texts.append(ep.task)
    if not states:
        raise ValueError(f"no episode of {dataset} matches tasks {list(tasks or [])}")
    s = torch.from_numpy(np.stack(states))
    if obs_steps is not None:  # policies with an observation history take (B, n_obs_steps, S)
        s = s[:, None].expand(-1, obs_steps, -1).contiguous()
    return {STATE_FEATURE: s, ENV_FEATURE: s.clone(), "action": torch.from_numpy(np.stack(chunks)),
            "action_is_pad": torch.from_numpy(np.stack(pads)), "task": texts}


def train_lora_adapter(
    base: str | Path, dataset: str | Path, out: str | Path, tasks: Sequence[str] | None = None, steps: int = 20,
    rank: int = 4, lr: float = 1e-2, batch_size: int = 64, seed: int = 0,
    targets: Sequence[str] | None = None,
) -> Path:
    """Train a PEFT LoRA adapter on a LeRobot policy folder for a few steps; write the adapter folder.

    The adapter folder is what ``PeftModel.save_pretrained`` writes (``adapter_config.json`` +
    ``adapter_model.safetensors``), plus the policy's config as LeRobot's trainer saves it.

    Args:
        base: the pretrained policy folder.
        dataset: the LeRobot dataset to train on.
        out: the adapter folder to write.
        tasks: keep only episodes with these task strings (instructions; None: all).
        steps: optimiser steps.
        rank: LoRA rank.
        lr: Adam learning rate.
        batch_size: frames per step.
        seed: sampling and initialisation seed.
        targets: LoRA target module names (default: ``LORA_TARGETS`` of the policy's type).
    """
    import_lerobot()
    from peft import LoraConfig

    from moira.policies.lerobot import load_lerobot

    torch.manual_seed(seed)
    policy, pre, _ = load_lerobot(base)
    cfg = policy.config
    horizon = getattr(cfg, "chunk_size", None) or cfg.horizon
    data = _training_batches(dataset, tasks, horizon, cfg.n_obs_steps if cfg.type == "diffusion" else None)
    targets = tuple(targets or LORA_TARGETS[cfg.type])
    n = len(data["task"])
    # init_lora_weights="gaussian": B starts non-zero too, so even a few steps make adapters that differ.
    peft_model = policy.wrap_with_peft(LoraConfig(r=rank, lora_alpha=2 * rank, target_modules=list(targets),
                                                  init_lora_weights="gaussian"))
    peft_model.train()
    opt = torch.optim.Adam([p for p in peft_model.parameters() if p.requires_grad], lr=lr)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        rows = rng.choice(n, size=min(batch_size, n), replace=False)
        batch = {k: (v[torch.from_numpy(rows)] if isinstance(v, torch.Tensor) else [v[i] for i in rows]) for k, v in data.items()}
        batch = pre(batch)
        loss = peft_model(batch)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = Path(out)
    peft_model.eval()
    peft_model.save_pretrained(out)
    policy.config.save_pretrained(out)
    return out
