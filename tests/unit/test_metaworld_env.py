"""Start states: every episode number is its own start state, past Meta-World's 50 per seed too."""

import numpy as np
import pytest

pytest.importorskip("metaworld")


def test_start_states_past_50_are_distinct_and_the_first_50_unchanged():
    from moira.data.metaworld_env import N_CONFIGS, block_seed, new_env, reset_to, task_configs

    env = new_env("reach-v3")
    obs = np.stack([reset_to(env, "reach-v3", 1000, k) for k in range(120)])
    # Object and goal positions (the hand starts in the same place every episode).
    varying = np.concatenate([obs[:, 4:7], obs[:, 36:39]], axis=1)
    assert len({tuple(np.round(r, 6)) for r in varying}) == 120
    # Episodes 0-49 are configuration k of the seed's own draw, as before the change.
    assert block_seed(1000, 0) == 1000
    env.set_task(task_configs("reach-v3", 1000)[7])
    ref, _ = env.reset()
    assert np.allclose(ref, obs[7])
    # Episode 50 + k is not episode k again.
    assert not np.allclose(obs[N_CONFIGS + 7], obs[7])
    # Deterministic: the same episode number gives the same start state.
    assert np.allclose(reset_to(env, "reach-v3", 1000, 77), obs[77])
