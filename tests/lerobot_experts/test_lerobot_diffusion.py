"""A diffusion policy's LoRA experts: under the same initial noise, every regime's mixed batch equals
LeRobot's own inference (``select_action`` on a PeftModel, its action queue read back)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from moira.serving import regime_names

TASKS = ("push-v3", "reach-v3")  # as in conftest.py


def _noise(observations):
    """(B, horizon 8, A 4) initial noise that depends on each observation only, not on its batch."""
    return torch.stack([
        torch.randn(8, 4, generator=torch.Generator().manual_seed(int(abs(float(o["observation/state"][0])) * 1e6)))
        for o in observations
    ])


def _reference(base, adapter, obs):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    policy = DiffusionPolicy.from_pretrained(str(base))
    inner = policy
    if adapter is not None:
        from peft import PeftModel

        policy = PeftModel.from_pretrained(policy, str(adapter))
    policy.eval()
    pre, post = make_pre_post_processors(inner.config, pretrained_path=str(base))
    x = torch.from_numpy(obs["observation/state"])
    batch = pre({"observation.state": x, "observation.environment_state": x, "task": obs["prompt"]})
    policy.reset()
    with torch.inference_mode():
        first = policy.select_action(batch, noise=_noise([obs]))
        chunk = torch.stack([first, *inner._queues["action"]], dim=1)  # the rest of LeRobot's action queue
    return post(chunk).numpy()[0]


@pytest.mark.parametrize("regime", regime_names())
def test_diffusion_adapters_equal_lerobot_inference_under_the_same_noise(lerobot_experts, diffusion_experts, inputs, regime):
    from moira.engine.lerobot_backend import lerobot_backend

    *_, by_task = lerobot_experts
    base, adapters = diffusion_experts
    folders = {"push": adapters["push-v3"], "reach": adapters["reach-v3"], "bare": None}
    backend = lerobot_backend(base, folders, regime=regime, inputs=inputs)
    backend.codec.noise = _noise
    assert backend.horizon == 4  # n_action_steps of its horizon-8 plan
    ids = ["reach", "push", "bare", "push"]
    rng = np.random.default_rng(5)
    obs = [{"observation/state": rng.normal(size=39).astype(np.float32), "prompt": by_task["push-v3"]} for _ in ids]
    mixed = backend.infer_batch(obs, ids)
    assert mixed.shape == (4, 4, 4)
    for i, e in enumerate(ids):
        np.testing.assert_allclose(mixed[i], _reference(base, folders[e], obs[i]), atol=1e-5)
    assert np.abs(mixed[1] - backend.infer_batch([obs[1]], ["reach"])[0]).max() > 1e-4
