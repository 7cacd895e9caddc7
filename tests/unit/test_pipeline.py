import numpy as np
import pytest

from moira.encoders import HashingEncoder
from moira.errors import InputError, UnknownNameError
from moira.pipeline import Moira
from moira.routers import make_router
from moira.testing import tiny_pool


class ConstPolicy:
    """Returns a chunk filled with its expert's index; counts resets."""

    def __init__(self, value: float):
        self.value, self.resets = value, 0

    def infer(self, obs):
        return {"actions": np.full((4, 2), self.value, dtype=np.float32)}

    def reset(self):
        self.resets += 1


@pytest.fixture
def moira():
    pool = tiny_pool()
    policies = {eid: ConstPolicy(float(i)) for i, eid in enumerate(pool.ids)}
    router = make_router("embedding", pool, encoder=HashingEncoder(512), descriptions="examples", cache=False)
    m = Moira(router, policies)
    m.policies = policies
    return m


def test_routes_once_per_episode_and_reroutes_on_new_prompt(moira):
    d = moira.start("open the top drawer")
    assert d.expert_id == "drawer"
    out = moira.infer({"observation/state": np.zeros(3)})
    assert out["expert"] == "drawer" and out["actions"][0, 0] == 0.0
    assert moira.policies["drawer"].resets == 1
    # Same prompt: no re-route. New prompt: re-route to the bowl expert.
    moira.infer({"prompt": "open the top drawer"})
    assert moira.policies["drawer"].resets == 1
    out = moira.infer({"prompt": "put the black bowl on the plate"})
    assert out["expert"] == "bowl" and out["actions"][0, 0] == 1.0
    assert set(out["timing"]) == {"infer_ms", "route_ms", "switch_ms"}


def test_fixed_expert_and_errors(moira):
    assert moira.start("anything at all", expert_id="bowl").router == "fixed"
    with pytest.raises(UnknownNameError):
        moira.start("anything", expert_id="nope")
    moira.reset()
    with pytest.raises(InputError, match="no episode started"):
        moira.infer({})
    with pytest.raises(InputError, match="empty"):
        moira.start("  ")
