"""The prompt router: prompts, modes, debiasing, answer parsing and leave-one-out.

A scripted ``KeywordLM`` (``moira.testing.lm``) stands in for a biased tiny LM: it reads the
labelled expert list out of the prompt, prefers the label whose description shares words with the
instruction, and adds a strong bias towards label "A" (the failure REFERENCE.md measured on
SmolLM2-135M). The randomly initialised tiny Llama runs the real transformers code paths.
"""

from __future__ import annotations


import numpy as np
import pytest

from moira.errors import EndpointError, InputError, UnknownNameError
from moira.experts import ExpertPool
from moira.routers import make_router
from moira.routers.lm_openai import OpenAIBackend
from moira.routers.prompt import NULL_CHANNEL_PREFIX, PromptRouter, parse_answer
from moira.testing.lm import KeywordLM, tiny_causal_lm

POOL = {
    "name": "kitchen",
    "experts": [
        {"id": "bowl", "name": "Bowl mover", "descriptions": {"simple": "picks up the black bowl and places it on the plate",
                                                              "abstract": "moves one item to a fixed spot"},
         "examples": [{"instruction": "put the black bowl on the plate", "task": "bowl-plate"},
                      {"instruction": "move the bowl from the stove to the plate", "task": "bowl-stove"}],
         "tasks": ["bowl-plate", "bowl-stove"]},
        {"id": "drawer", "name": "Drawer opener", "descriptions": {"simple": "opens and closes the drawer of the cabinet",
                                                                   "abstract": "operates sliding furniture parts"},
         "examples": [{"instruction": "open the top drawer", "task": "open-drawer"}],
         "tasks": ["open-drawer"]},
        {"id": "stove", "name": "Stove operator", "descriptions": {"simple": "turns the stove knob on or off",
                                                                   "abstract": "switches an appliance"},
         "examples": [{"instruction": "turn on the stove", "task": "stove-on"}], "tasks": ["stove-on"]},
    ],
}
QUERIES = {"pick the black bowl and put it on the plate": "bowl", "open the drawer": "drawer",
           "turn the stove on": "stove"}


@pytest.fixture
def pool() -> ExpertPool:
    return ExpertPool.from_dict(POOL)


def route_all(router) -> list[str]:
    return [d.predicted_id for d in router.route_batch(list(QUERIES))]


def test_registered_with_mode_and_description_in_its_name(pool):
    r = make_router("prompt", pool, mode="score", descriptions="abstract", backend=KeywordLM())
    assert isinstance(r, PromptRouter) and r.name == "prompt/score/abstract"
    assert make_router("prompt", pool, backend=KeywordLM()).name == "prompt/channel/simple+x6"
    assert make_router("prompt", pool, backend=KeywordLM(), channel_examples=0).name == "prompt/channel/simple"
    assert make_router("prompt", pool, backend=KeywordLM(), mode="score").name == "prompt/score/simple"


@pytest.mark.parametrize("kw, match", [
    ({"mode": "vote"}, "mode must be one of"),
    ({"descriptions": "examples"}, "shots=N"),
    ({"shots": -1}, "shots must be >= 0"),
    ({"permutations": 0}, "permutations must be >= 1"),
    ({"max_new_tokens": 0}, "max_new_tokens"),
])
def test_bad_options_are_input_errors(pool, kw, match):
    with pytest.raises(InputError, match=match):
        make_router("prompt", pool, backend=KeywordLM(), **kw)


def test_unknown_backend_and_template_get_did_you_mean(pool):
    with pytest.raises(UnknownNameError, match="openai"):
        make_router("prompt", pool, backend="opneai")
    with pytest.raises(UnknownNameError, match="numbered"):
        make_router("prompt", pool, backend=KeywordLM(), template="numberd")


def test_score_prompt_lists_every_expert_and_the_few_shot_examples(pool):
    r = PromptRouter(pool, mode="score", backend=KeywordLM(), shots=2)
    p = r.score_prefix([0, 1, 2])
    for lab, e in zip("ABC", pool, strict=True):
        assert f"{lab}. {e.descriptions.simple}" in p
    assert "Instruction: open the top drawer\nAnswer: B" in p
    assert "Instruction: move the bowl from the stove to the plate\nAnswer: A" in p
    # Rotated order: the drawer expert is listed first and answers change with it.
    q = r.score_prefix([1, 2, 0])
    assert "A. opens and closes the drawer" in q and "Instruction: open the top drawer\nAnswer: A" in q


def test_leave_one_out_drops_the_tasks_examples_from_the_prompt(pool):
    lm = KeywordLM()
    r = PromptRouter(pool, mode="score", backend=lm, permutations=1, calibrate=False)
    r.route("open the drawer", exclude_task="open-drawer")
    assert "open the top drawer" not in lm.prefixes[-1] and "turn on the stove" in lm.prefixes[-1]
    r.route("open the drawer")
    assert "open the top drawer" in lm.prefixes[-1]


def test_plain_label_scoring_collapses_and_debiasing_recovers(pool):
    # The biased LM picks label A for everything when asked plainly ...
    plain = PromptRouter(pool, mode="score", backend=KeywordLM(), calibrate=False, permutations=1)
    assert route_all(plain) == ["bowl", "bowl", "bowl"]
    # ... content-free calibration divides the label bias out ...
    cal = PromptRouter(pool, mode="score", backend=KeywordLM(), calibrate=True, permutations=1)
    assert route_all(cal) == list(QUERIES.values())
    # ... and averaging over every rotation of the order spreads it evenly over the experts.
    perm = PromptRouter(pool, mode="score", backend=KeywordLM(), calibrate=False, permutations=3)
    assert route_all(perm) == list(QUERIES.values())


def test_score_probabilities_are_distributions_in_pool_order(pool):
    r = PromptRouter(pool, mode="score", backend=KeywordLM(), permutations=3)
    scores, probs, raw, flags = r.score_batch(list(QUERIES), [None] * 3)
    assert probs.shape == scores.shape == (3, 3)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    np.testing.assert_allclose(scores, np.log(probs))
    assert raw == [None] * 3 and flags == [[], [], []]
    assert [pool.ids[i] for i in probs.argmax(axis=1)] == list(QUERIES.values())


def test_content_free_distribution_is_computed_once_per_prefix(pool):
    lm = KeywordLM()
    r = PromptRouter(pool, mode="score", backend=lm, calibrate=True, permutations=2)
    r.route("open the drawer")
    n = len(lm.prefixes)
    r.route("turn the stove on")
    assert len(lm.prefixes) - n == 2  # one query call per rotation, no new content-free calls
    assert len(r._cf_cache) == 2


def test_channel_scores_are_mean_token_log_likelihood_ratios_and_probs_the_posterior(pool):
    lm = KeywordLM()
    r = PromptRouter(pool, mode="channel", backend=lm, calibrate=False, channel_examples=0)
    assert r._channel_prefixes[1] == "a robot skill that opens and closes the drawer of the cabinet. An example instruction:"
    scores, probs, _, _ = r.score_batch(["open the drawer"], [None])
    *ll, null = lm.continuation_logprobs([*r._channel_prefixes, NULL_CHANNEL_PREFIX], " open the drawer")
    # Scores are per-token log-likelihood ratios against the expert-free prefix (what calibrated
    # abstention thresholds); the probabilities are the posterior of the raw likelihoods.
    np.testing.assert_allclose(scores[0], [x.mean() - null.mean() for x in ll])
    z = np.array([x.sum() for x in ll])
    np.testing.assert_allclose(probs[0], np.exp(z - z.max()) / np.exp(z - z.max()).sum())
    assert route_all(r) == list(QUERIES.values())


def test_channel_calibration_subtracts_each_experts_content_free_likelihood(pool):
    lm = KeywordLM()
    r = PromptRouter(pool, mode="channel", backend=lm, calibrate=True)
    raw = PromptRouter(pool, mode="channel", backend=lm, calibrate=False)
    s_cal, _, _, _ = r.score_batch(["open the drawer"], [None])
    s_raw, _, _, _ = raw.score_batch(["open the drawer"], [None])
    cf = np.mean([[x.mean() for x in lm.continuation_logprobs(r._channel_prefixes, " " + c)]
                  for c in ("N/A", "[MASK]")], axis=0)
    np.testing.assert_allclose(s_cal[0], s_raw[0] - cf)


def test_channel_prefixes_are_scored_in_one_batch_with_the_null_prefix(pool):
    lm = KeywordLM()
    r = PromptRouter(pool, mode="channel", backend=lm, calibrate=False)
    seen = []
    real = lm.continuation_logprobs
    lm.continuation_logprobs = lambda prefixes, text: seen.append(list(prefixes)) or real(prefixes, text)
    r.score_batch(["open the drawer"], [None])
    assert seen == [[*r._channel_prefixes, NULL_CHANNEL_PREFIX]]


@pytest.mark.parametrize("text, expect", [
    ("the task opens a drawer. Answer: B", 1),
    ("Answer: (C)", 2),
    ("I think the answer is A, not C", 0),
    ("expert 3 fits best", 2),
    ("A robot could do this; it is the Drawer opener", 1),
    ("this matches bowl", 0),
    ("so it is C.", 2),
    ("Answer: Z", None),
    ("no idea at all", None),
    ("A robot arm could do it", None),
])
def test_parse_answer_table(text, expect):
    names = [("bowl", "Bowl mover"), ("drawer", "Drawer opener"), ("stove", "Stove operator")]
    assert parse_answer(text, ["A", "B", "C"], names) == expect


def test_generate_mode_votes_over_rotations_and_keeps_the_raw_text(pool):
    lm = KeywordLM(answers=["Reasoning: it is a drawer. Answer: B"])
    r = PromptRouter(pool, mode="generate", backend=lm, permutations=1)
    d = r.route("open the drawer")
    assert d.predicted_id == "drawer" and d.confidence == 1.0 and "Answer: B" in d.raw_output
    assert "Reasoning: the task is to open the top drawer; expert B opens and closes" in lm.prefixes[-1]
    # Two rotations: label B means a different expert in each, so the votes split.
    r2 = PromptRouter(pool, mode="generate", backend=KeywordLM(answers=["Answer: B"]), permutations=2)
    probs = r2.score_batch(["open the drawer"], [None])[1][0]
    assert sorted(probs.tolist()) == [0.0, 0.5, 0.5]


def test_unparseable_generation_is_flagged_and_falls_back_to_score_mode(pool):
    lm = KeywordLM(answers=["hmm, hard to say"])
    r = PromptRouter(pool, mode="generate", backend=lm, permutations=1, calibrate=True)
    d = r.route("turn the stove on")
    assert "unparseable" in d.flags and "fallback:score" in d.flags
    assert d.predicted_id == "stove"  # score mode's (calibrated) pick
    assert d.raw_output == "hmm, hard to say"


def test_all_modes_run_on_a_real_tiny_transformer(pool):
    lm = tiny_causal_lm(seed=1)
    for mode in ("score", "channel", "generate"):
        r = PromptRouter(pool, mode=mode, backend=lm, permutations=2, max_new_tokens=4)
        decisions = r.route_batch(list(QUERIES), ["bowl-plate", None, None])
        for d in decisions:
            assert set(d.probabilities) == set(pool.ids)
            assert sum(d.probabilities.values()) == pytest.approx(1.0)
            assert d.router == f"prompt/{mode}/simple" + ("+x6" if mode == "channel" else "")
        one = r.route("open the drawer")
        assert one.probabilities == pytest.approx(decisions[1].probabilities, abs=1e-6)


def test_unreachable_endpoint_surfaces_as_endpoint_error(pool):
    r = make_router("prompt", pool, mode="score", backend=OpenAIBackend("http://127.0.0.1:1", model="m", timeout=5))
    with pytest.raises(EndpointError, match="127.0.0.1:1"):
        r.route("open the drawer")
    with pytest.raises(InputError, match="endpoint"):
        make_router("prompt", pool, backend="openai")


def test_labels_past_z_prefer_single_token_ones():
    class TwoLetterLM(KeywordLM):
        def label_ids(self, label):  # pretend only "AC" and "BB" are one token among two-letter labels
            return [1] if len(label) == 1 or label in ("AC", "BB") else [1, 2]

    experts = [{"id": f"e{i}", "name": f"E {i}", "descriptions": {"simple": f"does thing {i}", "abstract": f"x {i}"}}
               for i in range(29)]
    big = ExpertPool.from_dict({"name": "big", "experts": experts})
    r = PromptRouter(big, mode="score", backend=TwoLetterLM(), permutations=1)
    assert r.labels[:26] == [chr(65 + i) for i in range(26)] and r.labels[26:] == ["AC", "BB", "AA"]
    assert PromptRouter(big, mode="score", backend=KeywordLM(), permutations=1).labels[26:] == ["AA", "AB", "AC"]


def test_ablation_cli_refuses_an_unknown_config_and_renders_a_table():
    from typer.testing import CliRunner

    from moira.cli.lm import app, markdown

    r = CliRunner().invoke(app, ["ablation", "--configs", "chanel"])
    assert r.exit_code == 1 and "did you mean 'channel'" in r.output.lower()
    rows = [{"config": "channel", "descriptions": "simple", "variant": v, "macro_f1": f}
            for v, f in (("original", 1.0), ("perturbed", 0.95))]
    assert markdown(rows).splitlines()[-1] == "| channel | simple | 1.00 | 0.95 |"


def test_channel_examples_put_the_experts_examples_in_its_prefix_and_leave_one_out_hides_them(pool):
    lm = KeywordLM()
    r = PromptRouter(pool, mode="channel", backend=lm, channel_examples=2)
    assert r.name == "prompt/channel/simple+x2"
    drawer = pool.ids.index("drawer")
    ex = [x for x in pool.experts[drawer].examples][:2]
    full = r.channel_prefixes(None)[drawer]
    assert all(x.instruction in full for x in ex) and full.endswith("Another example instruction:")
    hidden = r.channel_prefixes(ex[0].task)[drawer]
    assert ex[0].instruction not in hidden
    seen = []
    real = lm.continuation_logprobs
    lm.continuation_logprobs = lambda prefixes, text: seen.append(list(prefixes)) or real(prefixes, text)
    r.score_batch(["open the drawer"], [ex[0].task])
    assert seen[-1][drawer] == hidden
