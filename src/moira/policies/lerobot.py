"""LeRobot policies as MoIRA experts, loaded through LeRobot's own factory and processors.

A LeRobot expert is a pretrained policy folder (``config.json`` + ``model.safetensors`` and the
``policy_preprocessor.json`` / ``policy_postprocessor.json`` pipelines, as ``save_pretrained``
writes them) and, optionally, a PEFT LoRA adapter trained on it (``wrap_with_peft``,
``lerobot-train --peft.method_type=LORA``). Two ways to run one:

* ``moira.engine.lerobot_backend.lerobot_backend`` — several adapters over **one** loaded policy, held by a MoIRA serving
  regime (resident, disk-swap, multi-LoRA; mixed-expert batches) exactly as the built-in backbone
  is. The regime's backbone is :class:`ChunkModule`: the policy's own modules under their own
  names (so an adapter's ``base_model.model.<module>`` keys fit), whose ``forward`` is the policy's
  ``predict_action_chunk``. The engine brokers the chunks.
* :class:`LeRobotPolicy` — one policy (with its adapter applied by PEFT, LeRobot's way) behind
  MoIRA's two-method ``Policy`` interface, plus LeRobot's own ``select_action`` queue.

Observations use MoIRA's keys (``observation/state``, ``prompt``, images ``observation/<name>``);
LeRobot feature ``observation.X`` reads ``observation/X`` (or ``observation.X``) unless the pool's
``policy.inputs`` maps it to another key. The routed instruction is the policy's ``task``.

LeRobot is optional (``make setup-lerobot`` builds ``.venv-lerobot``): nothing here imports it
until a LeRobot expert is loaded.

Usage::

    policy = LeRobotPolicy("experts/act-base", adapter="experts/act-push")
    policy.infer({"observation/state": state, "prompt": "push the puck"})["actions"]   # (H, A)
"""

from __future__ import annotations

import importlib.util
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from moira.errors import ConfigError, InputError, MissingDependencyError
from moira.types import OBS_PROMPT

__all__ = ["NOISE", "SEQUENCE_FIRST", "ChunkModule", "LeRobotCodec", "LeRobotPolicy", "import_lerobot", "load_lerobot"]

#: What to install when LeRobot is missing.
INSTALL_HINT = (
    "run `make setup-lerobot` (it builds .venv-lerobot with `pip install --no-deps lerobot==0.4.4` and LeRobot's "
    "own pins beside this torch) and use .venv-lerobot/bin/python"
)
_TASK = "task"
# Policies whose layers see activations sequence-first, (T, B, D): a fused multi-LoRA batch picks
# each row's adapter on dim 0, which is not the batch there, so their mixed batches run one
# forward pass per expert group (a switch is still a pointer change).
SEQUENCE_FIRST = frozenset({"act"})
# Policies whose predict_action_chunk returns n_action_steps actions rather than chunk_size.
_N_ACTION_STEPS_CHUNK = frozenset({"diffusion", "tdmpc", "vqbet"})
# Policies whose predict_action_chunk reads the observation queue select_action fills (``_queues``).
_QUEUED_OBSERVATIONS = frozenset({"diffusion", "tdmpc", "vqbet"})
#: Batch key of an optional initial noise tensor (B, horizon, A) for policies that sample one
#: (diffusion): set ``LeRobotCodec.noise`` to make inference a function of the observations.
NOISE = "noise"


def _torchvision_without_ops() -> None:
    """Let torchvision's Python parts import when its compiled ops cannot load.

    PyPI's Linux torchvision wheels are CUDA builds; with a CPU-only torch their ``_C`` library
    fails to load and ``import torchvision`` then dies registering fake kernels for ``nms`` /
    ``qnms``, ops that do not exist. Declaring those two schemas lets it import; its compiled ops
    (nms, roi_align, image decoding) still raise if called, and no LeRobot policy we serve calls them.
    """
    if "torchvision" in sys.modules:
        return
    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        return
    libs = sorted(Path(spec.origin).parent.glob("_C*.so")) + sorted(Path(spec.origin).parent.glob("_C*.pyd"))
    if libs:
        try:
            torch.ops.load_library(str(libs[0]))
            return
        except (OSError, RuntimeError):
            pass
    for op in ("nms", "qnms"):
        try:
            torch.library.define(f"torchvision::{op}", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        except RuntimeError:  # already declared (by an earlier call)
            pass


def import_lerobot() -> Any:
    """Import ``lerobot`` (and its policy factory), or fail with what to install."""
    if importlib.util.find_spec("lerobot") is None:
        raise MissingDependencyError(f"the Python package 'lerobot' is not installed (needed for LeRobot experts); {INSTALL_HINT}")
    _torchvision_without_ops()
    try:
        import lerobot
        import lerobot.policies.factory  # noqa: F401 - the part we use; fails early on a missing pin
    except ImportError as err:
        raise MissingDependencyError(f"LeRobot is installed but does not import ({err}); {INSTALL_HINT}") from None
    return lerobot


def load_lerobot(path: str | Path, device: str | torch.device = "cpu") -> tuple[nn.Module, Any, Any]:
    """A pretrained LeRobot policy folder → (policy in eval mode, preprocessor, postprocessor).

    The policy class comes from the folder's ``config.json`` (``type``) through LeRobot's factory;
    the processors are the folder's own pipelines, with their device step set to ``device``.

    Raises:
        ConfigError: the folder is not a LeRobot policy folder.
    """
    import_lerobot()
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = Path(path)
    missing = [n for n in ("config.json", "model.safetensors") if not (path / n).is_file()]
    if missing:
        raise ConfigError(f"{path}: not a LeRobot pretrained policy folder (missing {', '.join(missing)}; "
                          f"write one with policy.save_pretrained(folder))")
    cfg = PreTrainedConfig.from_pretrained(str(path))
    cfg.pretrained_path = str(path)
    cfg.device = str(device)
    policy = get_policy_class(cfg.type).from_pretrained(str(path), config=cfg)
    policy.to(device).eval()
    overrides = {"device_processor": {"device": str(device)}}
    try:
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides=overrides)
    except FileNotFoundError as err:
        raise ConfigError(f"{path}: the policy's processor files are missing ({err}); save them beside the policy with "
                          f"preprocessor.save_pretrained(folder) / postprocessor.save_pretrained(folder)") from None
    return policy, pre, post


class ChunkModule(nn.Module):
    """A LeRobot policy seen by a serving regime: its modules, its names, ``predict_action_chunk``.

    The module shares the policy's own ``_modules`` (and parameters and buffers) dicts instead of
    holding the policy as a child, so ``named_modules`` gives the names a PEFT adapter of the policy
    targets (``model.encoder.layers.0.linear1``), and a regime replacing a layer in place replaces
    the policy's. ``forward(**batch)`` runs ``policy.predict_action_chunk(batch)`` → (B, H, A),
    still normalised (the postprocessor unnormalises).
    """

    def __init__(self, policy: nn.Module):
        super().__init__()
        object.__setattr__(self, "policy", policy)  # a plain attribute: not a child, no name prefix
        self._modules = policy._modules
        self._parameters = policy._parameters
        self._buffers = policy._buffers

    def forward(self, **batch: Any) -> torch.Tensor:
        noise = batch.pop(NOISE, None)
        policy = self.policy
        if policy.config.type in _QUEUED_OBSERVATIONS:
            # One observation step (checked at load): the queue holds just this batch, as select_action
            # would leave it, so the chunk depends on this call's observations only.
            from lerobot.policies.utils import populate_queues

            queued = dict(batch)
            images = list(getattr(policy.config, "image_features", None) or [])
            if images:
                queued["observation.images"] = torch.stack([batch[k] for k in images], dim=-4)
            policy._queues = populate_queues(policy._queues, queued)
        return policy.predict_action_chunk(batch, **({"noise": noise} if noise is not None else {}))

    def train(self, mode: bool = True) -> ChunkModule:
        super().train(mode)
        self.policy.training = mode
        return self


class LeRobotCodec:
    """MoIRA observations ↔ LeRobot batches for one policy: its features, processors and shapes.

    Args:
        policy: the LeRobot policy (its ``config.input_features`` / ``output_features``).
        pre: its preprocessor pipeline (normalisation, tokenisation of the task, device).
        post: its postprocessor pipeline (unnormalisation, back to the CPU).
        inputs: LeRobot feature key → observation key, for features not read from ``observation/X``.
    """

    def __init__(self, policy: nn.Module, pre: Any, post: Any, inputs: Mapping[str, str] | None = None):
        cfg = policy.config
        self.pre, self.post = pre, post
        # observations → (B, horizon, A) initial noise of a sampling policy (None: the policy draws it).
        self.noise: Any = None
        self.features = {k: tuple(int(d) for d in f.shape) for k, f in cfg.input_features.items()}
        self.visual = {k for k, f in cfg.input_features.items() if getattr(f.type, "name", str(f.type)) == "VISUAL"}
        unknown = sorted(set(inputs or {}) - set(self.features))
        if unknown:
            raise ConfigError(f"policy inputs {unknown} are not input features of this {cfg.type} policy "
                              f"(its features: {sorted(self.features)})")
        self.sources = {k: [inputs[k]] if inputs and k in inputs else [k.replace("observation.", "observation/", 1), k]
                        for k in self.features}
        action = cfg.output_features.get("action")
        if action is None:
            raise ConfigError(f"this {cfg.type} policy has no 'action' output feature")
        self.action_dim = int(action.shape[0])
        # What predict_action_chunk returns: diffusion-style policies cut their horizon to n_action_steps,
        # the others return their whole chunk.
        if cfg.type in _N_ACTION_STEPS_CHUNK or getattr(cfg, "chunk_size", None) is None:
            self.horizon = int(cfg.n_action_steps)
        else:
            self.horizon = int(cfg.chunk_size)

    def _value(self, obs: Mapping[str, Any], key: str) -> Any:
        for src in self.sources[key]:
            if src in obs:
                return obs[src]
        raise InputError(f"the observation has no {' or '.join(map(repr, self.sources[key]))} (LeRobot feature {key!r}; "
                         f"got keys {sorted(map(str, obs))})")

    def _array(self, key: str, x: Any) -> np.ndarray:
        shape = self.features[key]
        if isinstance(x, np.ndarray) and x.dtype.kind in "OVcSUM":
            raise InputError(f"{key!r} must hold real numbers, got dtype {x.dtype}")
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError):
            raise InputError(f"{key!r} must be an array of shape {shape}, got {type(x).__name__}") from None
        if key in self.visual:
            if len(shape) == 3 and arr.shape == (shape[1], shape[2], shape[0]) != shape:
                arr = arr.transpose(2, 0, 1)  # (H, W, C), as cameras and openpi clients send it
            if arr.dtype == np.uint8:
                arr = arr.astype(np.float32) / 255.0
        arr = arr.astype(np.float32, copy=False)
        if arr.shape != shape:
            raise InputError(f"{key!r} must have shape {shape}, got {tuple(arr.shape)}")
        if not np.isfinite(arr).all():
            raise InputError(f"{key!r} holds NaN or infinite values")
        return arr

    def check(self, obs: Mapping[str, Any]) -> None:
        """``InputError`` with a one-line reason when ``obs`` cannot feed this policy."""
        if not isinstance(obs, Mapping):
            raise InputError(f"an observation must be a dict of arrays, got {type(obs).__name__}")
        for key in self.features:
            self._array(key, self._value(obs, key))

    def encode(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
        """Observations → the preprocessed batch (tensors only, batch dimension first)."""
        batch: dict[str, Any] = {
            key: torch.from_numpy(np.stack([self._array(key, self._value(o, key)) for o in observations]))
            for key in self.features
        }
        batch[_TASK] = [str(o.get(OBS_PROMPT, "")) for o in observations]
        out = self.pre(batch)
        # A regime splits a mixed batch by rows: only batched tensors survive (tokenised tasks do).
        kept = {k: v for k, v in out.items() if isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == len(observations)}
        if self.noise is not None:
            kept[NOISE] = self.noise(observations)
        return kept

    def decode(self, chunks: torch.Tensor) -> np.ndarray:
        """(B, H, A) normalised chunks → unnormalised float32 numpy."""
        return np.asarray(self.post(chunks).detach().cpu().numpy(), dtype=np.float32)

    def spec(self) -> dict[str, Any]:
        out = {self.sources[k][0]: {"shape": list(s), "dtype": "float32"} for k, s in self.features.items()}
        out[OBS_PROMPT] = {"shape": [], "dtype": "str"}
        return out


class LeRobotPolicy:
    """One LeRobot policy (optionally with its PEFT adapter) as a MoIRA ``Policy``.

    ``infer`` returns a whole chunk (``predict_action_chunk``); ``select_action`` returns one action
    from LeRobot's own action queue (or temporal ensembler); ``reset`` starts an episode;
    ``drop_queued_actions`` forgets queued actions when the expert changes mid-episode.

    Args:
        path: the pretrained policy folder.
        adapter: a PEFT adapter folder on it, applied with ``PeftModel.from_pretrained`` as
            LeRobot's ``make_policy`` does.
        device: where it runs.
        inputs: LeRobot feature key → observation key.
    """

    def __init__(self, path: str | Path, adapter: str | Path | None = None, device: str = "cpu",
                 inputs: Mapping[str, str] | None = None):
        policy, self.pre, self.post = load_lerobot(path, device)
        self.codec = LeRobotCodec(policy, self.pre, self.post, inputs)
        if adapter is not None:
            from peft import PeftModel

            policy = PeftModel.from_pretrained(policy, str(adapter)).eval()
        self.policy = policy

    def _batch(self, obs: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        self.codec.check(obs)
        return self.codec.encode([obs])

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(self._batch(obs))
        actions = self.codec.decode(chunk)[0]
        return {"actions": actions, "policy_timing": {"infer_ms": (time.perf_counter() - t0) * 1e3}}

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """(A,) the next action from LeRobot's queue (a new chunk is predicted when it runs dry)."""
        with torch.inference_mode():
            action = self.policy.select_action(self._batch(obs))
        return np.asarray(self.post(action).detach().cpu().numpy(), dtype=np.float32)[0]

    def reset(self) -> None:
        self.policy.reset()

    def drop_queued_actions(self) -> None:
        """Forget queued actions (newer LeRobot has ``drop_queued_actions``; 0.4.4 only ``reset``)."""
        drop = getattr(self.policy, "drop_queued_actions", None)
        (drop or self.policy.reset)()
