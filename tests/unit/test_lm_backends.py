"""LM backends: the local backend's prefix caching gives the uncached numbers, and the HTTP
backend speaks the OpenAI-compatible protocol (tested against httpx.MockTransport, no network)."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
import torch

from moira.errors import BackendError, EndpointError, InputError
from moira.routers.lm import LMBackend, TransformersLM, load_causal_lm
from moira.testing.lm import tiny_causal_lm
from moira.routers.lm_openai import OpenAIBackend

PREFIX = "Experts:\nA. picks up the bowl\nB. opens the drawer\n\nInstruction: open the drawer\nAnswer: B\n\n"
QUERIES = ["Instruction: pick up the black bowl\nAnswer:", "Instruction: N/A\nAnswer:"]


@pytest.fixture(scope="module")
def lm() -> TransformersLM:
    return tiny_causal_lm(seed=0)


def _full_label_logprob(lm: TransformersLM, prefix: str, query: str, label: str) -> float:
    """log P(" " + label | prefix + query) from one uncached pass over the whole text."""
    full, ids = lm.full_logprobs([prefix, query, " " + label])
    n = len(lm.label_ids(label))
    tgt = ids[-n:]
    return float(sum(full[len(ids) - n - 1 + t, tgt[t]] for t in range(n)))


def test_tiny_lm_is_an_lm_backend(lm):
    assert isinstance(lm, LMBackend)
    assert lm.tokenizer.decode(lm.encode("Answer: B\n")) == "Answer: B\n"


def test_cached_label_scores_equal_full_prompt_scores(lm):
    labels = ["A", "B", "AB"]  # with a character vocabulary every label is several tokens
    got = lm.label_logprobs(PREFIX, QUERIES, labels)
    for i, q in enumerate(QUERIES):
        for j, lab in enumerate(labels):
            assert got[i, j] == pytest.approx(_full_label_logprob(lm, PREFIX, q, lab), abs=1e-4)


def test_prefix_cache_is_not_mutated_by_queries(lm):
    first = lm.label_logprobs(PREFIX, QUERIES[:1], ["A", "B"])
    n = len(lm._prefix(PREFIX).ids)
    lm.label_logprobs(PREFIX, ["Instruction: something much longer than before\nAnswer:"], ["A", "B"])
    assert lm._prefix(PREFIX).cache.get_seq_length() == n
    np.testing.assert_allclose(lm.label_logprobs(PREFIX, QUERIES[:1], ["A", "B"]), first, atol=1e-6)


def test_batched_continuations_equal_separate_full_passes(lm):
    # Prefixes of different lengths: the batch is left-padded and must not leak padding.
    prefixes = ["a robot skill that picks up the bowl. An example instruction:", "short:", "mid length one:"]
    cont = " put the bowl on the plate"
    got = lm.continuation_logprobs(prefixes, cont)
    n = len(lm.encode(cont))
    for p, row in zip(prefixes, got, strict=True):
        full, ids = lm.full_logprobs([p, cont])
        ref = full[len(ids) - n - 1:-1].gather(1, torch.tensor(ids[-n:])[:, None])[:, 0].numpy()
        assert row.shape == (n,)
        np.testing.assert_allclose(row, ref, atol=1e-4)
    # Chunking the batch gives the same numbers.
    again = lm.continuation_logprobs(prefixes, cont, chunk=2)
    for a, b in zip(got, again, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_generate_is_greedy_bounded_and_repeatable(lm):
    a = lm.generate("You route.", "Experts:\nA. x\n", "Instruction: y\nReasoning:", max_new_tokens=6)
    b = lm.generate("You route.", "Experts:\nA. x\n", "Instruction: y\nReasoning:", max_new_tokens=6)
    assert a == b and len(a) <= 6
    # The static part's cache is back at its own length after generating.
    head, _ = lm.chat_parts("You route.", "Experts:\nA. x\n")
    assert lm._prefix(head).cache.get_seq_length() == len(lm._prefix(head).ids)


def test_empty_inputs_are_refused(lm):
    with pytest.raises(InputError, match="empty"):
        lm.continuation_logprobs(["p:"], "")
    with pytest.raises(InputError, match="static prompt prefix is empty"):
        lm.label_logprobs("", ["q"], ["A"])


def test_missing_local_model_names_the_path(tmp_path):
    with pytest.raises(InputError, match=str(tmp_path / "nope")):
        load_causal_lm(tmp_path / "nope")
    with pytest.raises(InputError, match="needs its tokenizer"):
        TransformersLM(object())


# -- OpenAI-compatible HTTP backend ----------------------------------------------------------------
def _server(record: list[dict]):
    """A fake vLLM: /v1/models, /v1/completions (top_logprobs or echo), /v1/chat/completions."""

    def handler(request: httpx.Request) -> httpx.Response:
        body = json.loads(request.content) if request.content else {}
        record.append({"path": request.url.path, "body": body})
        if request.url.path == "/v1/models":
            return httpx.Response(200, json={"data": [{"id": "smollm2-1.7b"}]})
        if request.url.path == "/v1/completions":
            choices = []
            for i, prompt in enumerate(body["prompt"]):
                if body.get("echo"):
                    # Pretend tokens are words; first token has no log-prob (as vLLM answers).
                    words, offs, pos = prompt.split(" "), [], 0
                    for w in words:
                        offs.append(pos)
                        pos += len(w) + 1
                    lps = [None] + [-0.5 * (k + 1) for k in range(len(words) - 1)]
                    choices.append({"index": i, "text": "x", "logprobs": {
                        "tokens": words + ["x"], "token_logprobs": lps + [-1.0], "text_offset": offs + [len(prompt)]}})
                else:
                    top = {" A": -2.0, " B": -0.5, "B": -1.5, " the": -3.0} if "bowl" in prompt else {" A": -0.1}
                    choices.append({"index": i, "text": " B", "logprobs": {"top_logprobs": [top]}})
            return httpx.Response(200, json={"choices": choices})
        if request.url.path == "/v1/chat/completions":
            return httpx.Response(200, json={"choices": [{"message": {"content": "it opens things. Answer: B\n\nInstruction: more"}}]})
        return httpx.Response(404, text="not found")

    return httpx.MockTransport(handler)


def test_http_label_logprobs_read_top_logprobs():
    rec: list[dict] = []
    be = OpenAIBackend("http://lm.local:8000", transport=_server(rec))
    out = be.label_logprobs("P\n", ["bowl q", "other q"], ["A", "B", "C"])
    # " B" and "B" are two spellings of one label: their probabilities add up.
    assert out[0, 1] == pytest.approx(np.logaddexp(-0.5, -1.5))
    assert out[0, 0] == pytest.approx(-2.0)
    assert out[0, 2] == pytest.approx(-4.0)  # absent: below the smallest returned value
    assert out[1, 0] == pytest.approx(-0.1) and out[1, 1] < out[1, 0]
    assert rec[0]["path"] == "/v1/models" and be.model == "smollm2-1.7b"
    body = rec[1]["body"]
    assert body["max_tokens"] == 1 and body["logprobs"] == 20 and body["prompt"] == ["P\nbowl q", "P\nother q"]


def test_http_continuation_logprobs_use_echo_offsets():
    rec: list[dict] = []
    be = OpenAIBackend("http://lm.local:8000/v1", model="m", transport=_server(rec))
    out = be.continuation_logprobs(["skill that x:", "y:"], " open the drawer")
    assert rec[0]["body"]["echo"] is True
    # "skill that x: open the drawer" → words 3, 4, 5 are the continuation's.
    np.testing.assert_allclose(out[0], [-1.5, -2.0, -2.5])
    np.testing.assert_allclose(out[1], [-0.5, -1.0, -1.5])


def test_http_generate_uses_chat_and_cuts_at_stop():
    rec: list[dict] = []
    be = OpenAIBackend("http://lm.local:8000", model="m", transport=_server(rec))
    text = be.generate("sys", "Experts: ...\n", "Instruction: q\nReasoning:", max_new_tokens=20, stop=["\n\n"])
    assert text == "it opens things. Answer: B"
    body = rec[0]["body"]
    assert rec[0]["path"] == "/v1/chat/completions" and body["messages"][0] == {"role": "system", "content": "sys"}
    assert body["messages"][1]["content"] == "Experts: ...\nInstruction: q\nReasoning:" and body["temperature"] == 0.0


def test_unreachable_endpoint_names_the_url_and_the_fix():
    def refuse(request):
        raise httpx.ConnectError("connection refused", request=request)

    be = OpenAIBackend("http://10.0.0.9:8000", model="m", transport=httpx.MockTransport(refuse))
    with pytest.raises(EndpointError, match=r"http://10\.0\.0\.9:8000/v1/completions.*start the server"):
        be.label_logprobs("p", ["q"], ["A"])


def test_closed_local_port_is_an_endpoint_error():
    be = OpenAIBackend("http://127.0.0.1:1", model="m", timeout=5.0)
    with pytest.raises(EndpointError, match="127.0.0.1:1"):
        be.generate("s", "p", "q")


def test_http_errors_and_missing_logprobs_are_explained():
    def answer(request):
        if request.url.path.endswith("/chat/completions"):
            return httpx.Response(500, text="model crashed")
        return httpx.Response(200, json={"choices": [{"index": 0, "text": "A"}]})  # no logprobs (Ollama)

    be = OpenAIBackend("http://h:1", model="m", transport=httpx.MockTransport(answer))
    with pytest.raises(EndpointError, match="HTTP 500: model crashed"):
        be.generate("s", "p", "q")
    with pytest.raises(BackendError, match="mode='generate'"):
        be.label_logprobs("p", ["q"], ["A"])
    with pytest.raises(BackendError, match="echoed prompt log-probabilities"):
        be.continuation_logprobs(["p"], " q")


def test_bad_endpoint_url_is_an_input_error():
    with pytest.raises(InputError, match="http"):
        OpenAIBackend("localhost:8000")
