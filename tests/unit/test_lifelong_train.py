"""The lifelong methods' training pieces on a tiny backbone and random data (no simulator): snapshots,
replay, EWC's penalty and Fisher, the memory, and ClosedLoop's aliases for adapters copied into a pool."""

import numpy as np
import pytest
import torch

from moira.data.lerobot import Episode
from moira.encoders import HashingEncoder
from moira.policies.metaworld_mlp import MetaWorldMLPConfig, TextCache
from moira.train.lifelong import Learner, LifelongTrainConfig, memory, pretrain_backbone
from moira.train.metaworld import make_samples

CFG = LifelongTrainConfig(steps=30, batch_size=16, lora_rank=2, lora_alpha=4, checkpoints=4, backbone_steps=5,
                          fisher_batches=3, er_memories=5, model=MetaWorldMLPConfig(hidden=16, text_proj=8))
TEXT = TextCache(HashingEncoder(384))


def _episodes(name, target, n=2, T=10, seed=0):
    rng = np.random.default_rng(seed)
    return [Episode(name, rng.normal(size=(T, 39)).astype(np.float32), np.full((T, 4), target, np.float32)) for _ in range(n)]


A, B = _episodes("open the door", 0.5), _episodes("press the button", -0.5, seed=1)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    # Tiny matrices: on a shared machine a second intra-op thread only spins (10x slower here).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def backbone(_one_thread):
    return pretrain_backbone(A, CFG, TEXT, seed=0)


def _mse(model, eps):
    s = make_samples(eps, CFG.model.horizon, TEXT)
    with torch.no_grad():
        return float(torch.mean((model(state=s.states, text=s.texts[s.text_rows]) - s.targets) ** 2))


def test_checkpoint_steps_include_the_zero_shot_one_and_the_last():
    assert LifelongTrainConfig(checkpoints=5).checkpoint_steps(500) == [0, 125, 250, 375, 500]
    assert CFG.checkpoint_steps(60) == [0, 20, 40, 60]


def test_backbone_is_frozen_and_sees_only_its_episodes(backbone):
    assert not any(p.requires_grad for p in backbone.parameters())
    states = np.concatenate([e.states for e in A])
    np.testing.assert_allclose(backbone.state_mean.numpy(), states.mean(0), atol=1e-6)


def test_a_stage_writes_every_snapshot_and_restores_the_chosen_one(backbone, tmp_path):
    lr = Learner.fresh(backbone, CFG, seed=1)
    before = _mse(lr.model, B)
    dirs = [tmp_path / f"e{e}" for e in range(CFG.checkpoints)]
    st = lr.train_stage(make_samples(B, CFG.model.horizon, TEXT), CFG, seed=2, out_dirs=dirs)
    assert st.steps == 30 and st.samples == 30 * 16 and all((d / "adapter_model.safetensors").is_file() for d in dirs)
    trained = _mse(lr.model, B)
    assert trained < before
    lr.restore(0)  # e = 0 is the state before the first step: PEFT's B = 0, the backbone itself
    assert _mse(lr.model, B) == pytest.approx(before, abs=1e-7)
    with torch.no_grad():
        assert _mse(lr.model, B) == pytest.approx(float(torch.mean((backbone(
            state=make_samples(B, 4, TEXT).states, text=make_samples(B, 4, TEXT).texts[make_samples(B, 4, TEXT).text_rows])
            - make_samples(B, 4, TEXT).targets) ** 2)), abs=1e-7)
    lr.restore(CFG.checkpoints - 1)
    assert _mse(lr.model, B) == pytest.approx(trained, abs=1e-7)


def test_replay_keeps_the_earlier_family_and_is_counted(backbone, tmp_path):
    def run(replay):
        lr = Learner.fresh(backbone, CFG, seed=1)
        lr.train_stage(make_samples(A, 4, TEXT), CFG, 2, [tmp_path / f"a{e}" for e in range(4)])
        mem = make_samples(A, 4, TEXT) if replay else None
        st = lr.train_stage(make_samples(B, 4, TEXT), CFG, 3, [tmp_path / f"b{e}" for e in range(4)], replay=mem)
        return _mse(lr.model, A), st

    seq, st_seq = run(False)
    er, st_er = run(True)
    assert er < seq and st_er.samples == 2 * st_seq.samples


def test_ewc_anchors_the_adapter_where_sequential_fine_tuning_drifts(backbone, tmp_path):
    def drift(lam):
        cfg = LifelongTrainConfig(**{**CFG.__dict__, "ewc_lambda": lam})
        lr = Learner.fresh(backbone, cfg, seed=1)
        lr.train_stage(make_samples(A, 4, TEXT), cfg, 2, [tmp_path / f"a{e}" for e in range(4)])
        lr.end_stage_ewc(make_samples(A, 4, TEXT), cfg, 5)
        anchor = {k: v.clone() for k, v in lr.anchor.items()}
        lr.train_stage(make_samples(B, 4, TEXT), cfg, 3, [tmp_path / f"b{e}" for e in range(4)], ewc=True)
        return sum(float(torch.sum(lr.fisher[n] * (p.detach() - anchor[n]) ** 2))
                   for n, p in lr.model.named_parameters() if n in anchor)

    assert drift(1e9) < 0.01 * drift(0.0)


def test_online_fisher_decays_the_old_estimate(backbone, tmp_path):
    cfg = LifelongTrainConfig(**{**CFG.__dict__, "ewc_gamma": 0.5})
    lr = Learner.fresh(backbone, cfg, seed=1)
    lr.train_stage(make_samples(A, 4, TEXT), cfg, 2, [tmp_path / f"a{e}" for e in range(4)])
    lr.end_stage_ewc(make_samples(A, 4, TEXT), cfg, 5)
    first = {k: v.clone() for k, v in lr.fisher.items()}
    lr.end_stage_ewc(make_samples(A, 4, TEXT), cfg, 5)  # the same data and parameters: F = 0.5 F + F
    for k in first:
        torch.testing.assert_close(lr.fisher[k], 1.5 * first[k])


def test_memory_keeps_at_most_n_rows_of_each_group():
    s = make_samples(A + B, 4, TEXT)
    n_a = sum(len(e.actions) for e in A)
    mem = memory(s, [np.arange(n_a), np.arange(n_a, len(s))], 7, seed=0)
    assert len(mem) == 14
    rows = {tuple(x) for x in mem.states.numpy().round(5)}
    assert len(rows) == 14  # drawn without replacement


def test_closed_loop_alias_reuses_the_rollouts_of_the_same_weights(monkeypatch):
    from moira.benchmarks.metaworld_eval import ClosedLoop, EpisodeJob
    from moira.engine import Engine
    from moira.routers import make_router
    from moira.testing import EchoBackend, hashing_encoder, tiny_pool

    pool = tiny_pool()
    eng = Engine(make_router("embedding", pool, encoder=hashing_encoder()), EchoBackend(pool.ids, state_dim=39))
    loop = ClosedLoop(seed=0, max_steps=5)
    calls = []

    def fake(engine, episodes, keys):
        calls.append(keys)
        for k in keys:
            loop._done[k] = (k[3] % 2 == 0, 3)

    monkeypatch.setattr(loop, "_simulate", fake)
    jobs = [EpisodeJob("t", "open the top drawer", "drawer", k) for k in range(3)]
    first = loop.run(eng, jobs)
    loop.alias("bowl", "drawer")
    again = loop.run(eng, [EpisodeJob("t", "open the top drawer", "bowl", k) for k in range(3)])
    assert len(calls) == 1 and [r.success for r in again] == [r.success for r in first]
    assert all(r.reused and r.expert == "bowl" for r in again)
    other = loop.run(eng, [EpisodeJob("t", "open the top drawer", "generalist", 0)])
    assert len(calls) == 2 and not other[0].reused
