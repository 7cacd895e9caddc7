"""A running server grows without a restart: its pool reloaded from the manifest on disk (POST
/v1/pool/reload), under 8 connected robots, with genuine PEFT adapters on a tiny MLP in the real
multi-LoRA regime; and every failure leaves the old pool serving, saying why."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest
import torch
import yaml

from moira.engine import Engine, RegimeBackend, check_state
from moira.experts import load_pool
from moira.routers import make_router
from moira.server.app import ServerConfig, build_app
from moira.server.reload import PoolReloader, PoolSource
from moira.serving import make_regime
from moira.testing import TINY_POOL, hashing_encoder
from moira.testing.processes import serve_in_thread
from moira.testing.serving import AdapterSpec, TinyMLP, write_random_adapters

STATE = "observation/state"
DRAWER, BOWL, CUP = "open the top drawer", "put the black bowl on the plate", "pour water into the cup"
CUP_EXPERT = {"id": "cup", "name": "Cup specialist",
              "descriptions": {"simple": "pours water into the cup", "abstract": "handles liquids"},
              "examples": [{"instruction": CUP, "task": "pour-cup"}], "tasks": ["pour-cup"]}


def _router(name, pool):
    return make_router("embedding", pool, encoder=hashing_encoder(512), descriptions="examples", cache=False)


class Fleet:
    """A pool folder with adapters for its experts (and one more, ``cup``, not in the manifest yet)."""

    def __init__(self, root):
        torch.manual_seed(0)
        self.root = root
        self.backbone = TinyMLP(d_in=3, hidden=32, d_out=8)
        ids = ["drawer", "bowl", "generalist", "cup"]
        self.adapters = write_random_adapters(self.backbone, root / "adapters", [AdapterSpec(seed=s + 1) for s in range(4)], ids)
        self.data = {**TINY_POOL, "name": "tiny-disk",
                     "experts": [{**e, "adapter": f"adapters/{e['id']}"} for e in TINY_POOL["experts"]]}
        self.write()

    def write(self, data=None):
        (self.root / "pool.yaml").write_text(yaml.safe_dump(data or self.data, sort_keys=False))

    def backend(self):
        pool = load_pool(self.root / "pool.yaml")
        regime = make_regime("multi-lora", TinyMLP(d_in=3, hidden=32, d_out=8),
                             {e.id: pool.adapter_path(e.id) for e in pool})
        regime.backbone.load_state_dict(self.backbone.state_dict(), strict=False)
        return RegimeBackend(regime, _encode, _decode, 4, 2, check=lambda o: check_state(o, STATE, 3),
                             spec={STATE: {"shape": [3], "dtype": "float32"}})

    def reference(self):
        """Every adapter (cup included) in a regime of its own: the actions each expert must give."""
        regime = make_regime("multi-lora", TinyMLP(d_in=3, hidden=32, d_out=8), dict(self.adapters))
        regime.backbone.load_state_dict(self.backbone.state_dict(), strict=False)
        return regime


def _encode(observations):
    return torch.from_numpy(np.stack([np.asarray(o[STATE], np.float32) for o in observations]))


def _decode(out):
    return out.detach().numpy().reshape(-1, 4, 2)


def _expected(reference, expert, state):
    with torch.inference_mode():
        return _decode(reference.infer(torch.from_numpy(np.asarray(state, np.float32)[None]), expert))[0]


@pytest.fixture
def fleet(tmp_path):
    return Fleet(tmp_path)


def _engine(fleet):
    pool = load_pool(fleet.root / "pool.yaml")
    return Engine(_router(None, pool), fleet.backend(), route_cache=64)


def test_a_live_reload_under_eight_robots_loses_no_request_and_mixes_no_actions(fleet):
    from moira.client import WebsocketClient

    engine = _engine(fleet)
    reference = fleet.reference()
    app = build_app(engine, ServerConfig(), source=PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    prompts = [DRAWER, BOWL] * 4
    want = {DRAWER: "drawer", BOWL: "bowl"}
    errors, replies = [], {k: [] for k in range(8)}
    stop = threading.Event()
    with serve_in_thread(app, lifespan="on") as port:

        def robot(k):
            rng = np.random.default_rng(k)
            try:
                with WebsocketClient("127.0.0.1", port, timeout=30) as ws:
                    while not stop.is_set():
                        s = rng.normal(size=3).astype(np.float32)
                        replies[k].append((s, ws.infer({STATE: s, "prompt": prompts[k]})))
            except Exception as err:  # noqa: BLE001 - reported below
                errors.append(err)

        threads = [threading.Thread(target=robot, args=(k,)) for k in range(8)]
        for t in threads:
            t.start()
        while min(len(r) for r in replies.values()) < 10:
            time.sleep(0.01)
        before = httpx.get(f"http://127.0.0.1:{port}/healthz").json()
        fleet.data["experts"].append({**CUP_EXPERT, "adapter": "adapters/cup"})
        fleet.write()  # as moira pools add-expert leaves it
        r = httpx.post(f"http://127.0.0.1:{port}/v1/pool/reload", timeout=30)
        assert r.status_code == 200, r.text
        report = r.json()
        n_at_reload = {k: len(v) for k, v in replies.items()}
        while min(len(replies[k]) - n_at_reload[k] for k in replies) < 10:
            time.sleep(0.01)
        with WebsocketClient("127.0.0.1", port, timeout=30) as newcomer:  # the new skill, without a restart
            assert newcomer.metadata["experts"] == ["drawer", "bowl", "generalist", "cup"]
            cup_state = np.float32([0.3, -0.2, 0.1])
            out = newcomer.infer({STATE: cup_state, "prompt": CUP})
        stop.set()
        for t in threads:
            t.join(30)
        after = httpx.get(f"http://127.0.0.1:{port}/healthz").json()
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics").text
    assert not errors, errors
    assert report["added"] == ["cup"] and report["version"] == 2 and after["pool_version"] == 2
    assert before["pool_fingerprint"] != after["pool_fingerprint"]
    assert 'moira_pool_reloads_total{outcome="ok"} 1.0' in metrics and "moira_pool_version 2.0" in metrics
    for k, rows in replies.items():  # every robot, before and after: its own expert, one episode
        assert len({r["episode_id"] for _, r in rows}) == 1
        for s, r in rows:
            assert r["expert"] == want[prompts[k]]
            np.testing.assert_allclose(r["actions"], _expected(reference, r["expert"], s), atol=1e-5)
    assert out["expert"] == "cup"
    np.testing.assert_allclose(out["actions"], _expected(reference, "cup", cup_state), atol=1e-5)


def test_a_reload_that_fails_leaves_the_old_pool_serving_and_says_why(fleet, tmp_path):
    engine = _engine(fleet)
    reloader = PoolReloader(engine, PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    served = list(engine.backend.expert_ids)
    engine.start(DRAWER, episode_id="live")

    def unchanged():
        assert engine.backend.expert_ids == served and engine.pool.ids == ["drawer", "bowl", "generalist"]
        assert reloader.version == 1
        assert engine.infer({"live": {STATE: np.zeros(3, np.float32)}})["live"].expert == "drawer"

    (fleet.root / "pool.yaml").write_text("experts: [{id: 'no name'}]")  # does not validate
    with pytest.raises(Exception, match="invalid pool manifest"):
        reloader.reload()
    unchanged()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "adapter_config.json").write_text((fleet.adapters["cup"] / "adapter_config.json").read_text())
    (bad / "adapter_model.safetensors").write_bytes(b"\0" * 64)
    fleet.write({**fleet.data, "experts": [*fleet.data["experts"], {**CUP_EXPERT, "adapter": str(bad)}]})
    with pytest.raises(Exception, match="adapter_model.safetensors"):
        reloader.reload()
    unchanged()
    other = [{**e, "adapter": "adapters/cup"} if e["id"] == "drawer" else e for e in fleet.data["experts"]]
    fleet.write({**fleet.data, "experts": other})  # a live expert's weights changed under it
    with pytest.raises(Exception, match=r"\['drawer'\] .* other weights than the ones served, and live episodes run"):
        reloader.reload()
    unchanged()


def test_an_expert_that_leaves_the_pool_is_kept_while_an_episode_runs_on_it(fleet):
    engine = _engine(fleet)
    reloader = PoolReloader(engine, PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    engine.start(BOWL, episode_id="on-bowl")
    without = [e for e in fleet.data["experts"] if e["id"] not in ("bowl", "generalist")]
    fleet.write({**fleet.data, "fallback": None, "experts": without})
    report = reloader.reload()
    assert report["removed"] == ["bowl", "generalist"] and report["kept_for_live_episodes"] == ["bowl"]
    assert "bowl" in engine.backend.expert_ids and "generalist" not in engine.backend.expert_ids
    assert engine.infer({"on-bowl": {STATE: np.zeros(3, np.float32)}})["on-bowl"].expert == "bowl"
    assert engine.route([DRAWER])[0].expert_id == "drawer" and engine.pool.ids == ["drawer"]


def _served_equals(engine, reference, expert, adapter_of):
    """The served expert's actions are those of reference adapter ``adapter_of``."""
    state = np.float32([0.2, -0.1, 0.4])
    with torch.inference_mode():
        x = torch.from_numpy(state[None])
        served = engine.backend.regime.infer(x, expert)
        want = reference.infer(x, adapter_of)
    return bool(torch.allclose(served, want, atol=1e-6))


def test_an_expert_kept_for_its_episode_goes_when_the_episode_ends_and_comes_back_with_its_new_weights(fleet):
    engine = _engine(fleet)
    reference = fleet.reference()
    reloader = PoolReloader(engine, PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    engine.start(BOWL, episode_id="on-bowl")
    fleet.write({**fleet.data, "experts": [e for e in fleet.data["experts"] if e["id"] != "bowl"]})
    assert reloader.reload()["kept_for_live_episodes"] == ["bowl"]
    engine.end("on-bowl")
    assert reloader.collect() == ["bowl"] and "bowl" not in engine.backend.expert_ids and not reloader.pending
    # bowl comes back with other weights (the cup adapter): served with those, not with its old ones
    back = [*fleet.data["experts"]]
    back[1] = {**back[1], "adapter": "adapters/cup"}
    fleet.write({**fleet.data, "experts": back})
    assert reloader.reload()["added"] == ["bowl"]
    assert _served_equals(engine, reference, "bowl", "cup")


def test_an_idle_expert_whose_weights_changed_is_served_with_the_new_ones(fleet):
    engine = _engine(fleet)
    reference = fleet.reference()
    reloader = PoolReloader(engine, PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    assert _served_equals(engine, reference, "bowl", "bowl")
    changed = [{**e, "adapter": "adapters/cup"} if e["id"] == "bowl" else e for e in fleet.data["experts"]]
    fleet.write({**fleet.data, "experts": changed})
    report = reloader.reload()
    assert report["replaced"] == ["bowl"] and report["added"] == []
    assert _served_equals(engine, reference, "bowl", "cup")


def test_an_episode_begun_while_adapters_load_keeps_its_leaving_expert(fleet):
    """Old race: who runs on what was read before the new adapters loaded; an episode begun meanwhile
    on an expert about to leave had it dropped from under it."""
    from moira.engine import fixed_decision

    engine = _engine(fleet)
    reloader = PoolReloader(engine, PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    real = engine.backend.add_experts

    def slow_add(pool, ids):
        engine.begin("late", fixed_decision(BOWL, "bowl"))  # routed by the old router meanwhile
        real(pool, ids)

    engine.backend.add_experts = slow_add
    data = {**fleet.data, "experts": [*[e for e in fleet.data["experts"] if e["id"] != "bowl"],
                                      {**CUP_EXPERT, "adapter": "adapters/cup"}]}
    fleet.write(data)
    report = reloader.reload()
    assert report["kept_for_live_episodes"] == ["bowl"] and "bowl" in engine.backend.expert_ids
    assert engine.infer({"late": {STATE: np.zeros(3, np.float32)}})["late"].expert == "bowl"


def test_a_reload_whose_swap_fails_puts_back_exactly_what_was_served(fleet, monkeypatch):
    engine = _engine(fleet)
    reference = fleet.reference()
    reloader = PoolReloader(engine, PoolSource(str(fleet.root / "pool.yaml"), make_router=_router))
    changed = [{**e, "adapter": "adapters/cup"} if e["id"] == "bowl" else e for e in fleet.data["experts"]]
    fleet.write({**fleet.data, "experts": [*changed, {**CUP_EXPERT, "adapter": "adapters/cup"}]})

    def broken_swap(router, fallback=None):
        raise RuntimeError("swap failed")

    monkeypatch.setattr(engine, "swap", broken_swap)
    with pytest.raises(RuntimeError, match="swap failed"):
        reloader.reload()
    assert set(engine.backend.expert_ids) == {"drawer", "bowl", "generalist"}
    assert "cup" not in engine.backend.expert_ids and reloader.version == 1
    assert _served_equals(engine, reference, "bowl", "bowl")  # its old weights, put back
