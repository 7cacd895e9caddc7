"""A local LM given by path loads when an instruction first reaches it, not when a router is built:
a cascade whose embedding stage decides never loads its LM; a missing model is still refused at once."""

import pytest

from moira.errors import InputError
from moira.routers import lm_transformers as lmt
from moira.routers import make_router
from moira.routers.lm_transformers import TransformersLM
from moira.testing import hashing_encoder, tiny_pool
from moira.testing.lm import tiny_causal_lm


@pytest.fixture
def counted_loads(tmp_path, monkeypatch):
    """A model path whose loads are counted (a tiny random Llama stands in for the model)."""
    path = tmp_path / "lm"
    path.mkdir()
    loads = []

    def load(p, gguf_file=None, device="cpu"):
        loads.append(p)
        lm = tiny_causal_lm(seed=1)
        return lm.model, lm.tokenizer

    monkeypatch.setattr(lmt, "load_causal_lm", load)
    return path, loads


def test_a_model_given_by_path_loads_on_first_use(counted_loads):
    path, loads = counted_loads
    lm = TransformersLM(path, label="counted")
    assert loads == [] and not lm.loaded and lm.name == "counted"
    lm.continuation_logprobs(["a robot skill"], " open the drawer")
    assert len(loads) == 1 and lm.loaded
    lm.continuation_logprobs(["a robot skill"], " close it")
    assert len(loads) == 1


def test_a_missing_model_is_refused_when_the_backend_is_made(tmp_path):
    with pytest.raises(InputError, match="no language model at"):
        TransformersLM(tmp_path / "nothing-here")


def _cascade(path):
    # The novelty gate: an instruction within cosine 0.9 of an example is decided by the embedding stage.
    return make_router("cascade", tiny_pool(), encoder=hashing_encoder(), backend=TransformersLM(path),
                       embedding_descriptions="examples", gate_on="novelty", lm_weight=1.0,
                       embedding_options={"novelty_threshold": 0.9})


def test_a_cascade_loads_its_lm_only_for_an_instruction_that_reaches_it(counted_loads):
    path, loads = counted_loads
    router = _cascade(path)
    assert loads == []  # built, its options checked, and no model in memory
    near = router.route("open the top drawer")  # an example, word for word: not novel
    assert "embedding-decided" in near.flags and loads == []
    far = router.route("water the plants in the garden")
    assert "novel" in far.flags and "embedding-decided" not in far.flags
    assert len(loads) == 1
