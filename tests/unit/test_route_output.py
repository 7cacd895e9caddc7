"""What `moira route` and `moira eval routing` tell the user: an abstention first and loud, the
expert that runs apart from the best-scoring one, a warning when the pool cannot abstain, and bad
input refused before any model loads."""

import json

import pytest
import yaml
from rich.console import Console
from typer.testing import CliRunner

from moira.cli.decision import decision_json, print_decision
from moira.cli.main import app
from moira.encoders import HashingEncoder
from moira.routers import embedding as embedding_module
from moira.routers.calibration import calibration_warning, min_texts
from moira.testing import TINY_POOL, tiny_pool
from moira.testing.routers import make_test_router


def _decision(pool, text, **cfg):
    return make_test_router("embedding", pool, **cfg).route(text)


def _shown(d) -> str:
    con = Console(record=True, width=200)
    print_decision(d, con)
    return con.export_text()


def test_an_out_of_scope_decision_with_a_fallback_reads_as_abstained_first():
    d = _decision(tiny_pool(), "make me a sandwich", score_threshold=0.99)
    text = _shown(d)
    first = text.splitlines()[0]
    assert first.startswith("OUT OF SCOPE → fallback generalist")
    # The reason quotes the score that decided and its threshold, not the softmax confidence.
    assert f"best score {d.top_score:.4f} is below the calibrated threshold 0.9900" in text
    assert "chosen" not in text
    row = next(line for line in text.splitlines() if line.startswith(f"│ {d.predicted_id}"))
    assert "best, not served" in row


def test_a_refusal_says_so_and_json_serves_nobody():
    pool = tiny_pool(fallback=None)
    d = _decision(pool, "make me a sandwich", score_threshold=0.99)
    assert d.outcome == "refused" and d.served_id is None
    assert _shown(d).splitlines()[0].startswith("OUT OF SCOPE → refused")
    j = decision_json(d)
    # The would-be pick is kept apart from the expert that runs (none).
    assert j["expert"] is None and j["predicted_id"] == d.predicted_id and j["outcome"] == "refused"
    assert j["score_threshold"] == 0.99 and "below the calibrated threshold" in j["reason"]


def test_a_routed_decision_names_the_served_expert():
    d = _decision(tiny_pool(), "open the top drawer", score_threshold=-1.0)
    assert d.outcome == "routed"
    assert _shown(d).splitlines()[0].startswith("→ drawer")
    assert decision_json(d)["expert"] == "drawer" and decision_json(d)["reason"] is None


def test_a_low_confidence_abstention_quotes_the_confidence_gate():
    d = _decision(tiny_pool(), "open the top drawer", threshold=0.999999)
    assert d.abstained and d.outcome == "fallback"
    assert "low confidence" in d.reason and "confidence threshold 1.000" in d.reason


# -- the calibration warning ----------------------------------------------------------------------
def test_an_uncalibrated_router_gets_a_warning_with_the_command_that_fixes_it(tmp_path):
    path = tmp_path / "pool.yaml"
    path.write_text(yaml.safe_dump(TINY_POOL))
    from moira.experts import load_pool

    pool = load_pool(path)
    r = make_test_router("embedding", pool)
    w = calibration_warning(pool, r)
    assert w is not None and r.name in w and "never abstains" in w
    assert f"`moira calibrate --pool {path}`" in w and f"at least {min_texts(0.05)} in-scope texts" in w
    # Another router than the pool's own: the command names it and its texts.
    w = calibration_warning(pool, make_test_router("embedding", pool, descriptions="abstract"))
    assert f"--pool {path} --descriptions abstract`" in w


def test_a_calibrated_or_thresholded_router_gets_no_warning():
    pool = tiny_pool(calibration=[{"router": "embedding/simple", "model": "hashing-256", "score_threshold": 0.2,
                                   "alpha": 0.05, "n": 19}])
    assert calibration_warning(pool, make_test_router("embedding", pool)) is None
    assert calibration_warning(tiny_pool(), make_test_router("embedding", tiny_pool(), score_threshold=0.3)) is None


def test_a_builtin_pool_is_named_by_its_name():
    from moira.experts import load_pool

    pool = load_pool("gr1-embodiments")
    r = make_test_router("embedding", pool, descriptions="abstract")
    assert "`moira calibrate --pool gr1-embodiments --descriptions abstract`" in calibration_warning(pool, r)


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2, 0.3, 0.5, 0.01])
def test_min_texts_is_the_smallest_count_with_a_finite_threshold(alpha):
    from moira.errors import InputError
    from moira.routers.calibration import conformal_threshold

    n = min_texts(alpha)
    conformal_threshold([0.5] * n, alpha)
    with pytest.raises(InputError, match=f"at least {n} in-scope texts"):
        conformal_threshold([0.5] * (n - 1), alpha)


# -- the CLI ----------------------------------------------------------------------------------------
@pytest.fixture
def hashing_routers(monkeypatch):
    """The CLI's embedding router on the hashing encoder (no model)."""
    monkeypatch.setattr(embedding_module, "routing_encoder", lambda model=None: HashingEncoder(256))


@pytest.fixture
def pool_file(tmp_path):
    path = tmp_path / "pool.yaml"
    path.write_text(yaml.safe_dump(TINY_POOL))
    return path


def _err(res):
    return res.stderr if hasattr(res, "stderr") else res.output


def test_route_warns_on_stderr_when_the_pool_has_no_calibration(hashing_routers, pool_file):
    res = CliRunner().invoke(app, ["route", "--pool", str(pool_file), "--json", "make me a sandwich"])
    assert res.exit_code == 0, res.output
    assert "warning:" in _err(res) and "no calibration for router embedding/simple" in _err(res)
    assert json.loads(res.stdout)["outcome"] == "routed"  # stdout stays one JSON object


def test_eval_routing_warns_on_stderr_when_the_pool_has_no_calibration(hashing_routers, pool_file, tmp_path):
    tasks = tmp_path / "tasks.jsonl"
    tasks.write_text(json.dumps({"instruction": "open the top drawer", "expert": "drawer"}) + "\n")
    res = CliRunner().invoke(app, ["eval", "routing", "--pool", str(pool_file), "--tasks", str(tasks), "--json"])
    assert res.exit_code == 0, res.output
    assert "no calibration for router embedding/simple" in _err(res)


def test_a_calibrated_pool_routes_without_a_warning(hashing_routers, tmp_path):
    data = {**TINY_POOL, "calibration": [{"router": "embedding/simple", "model": "hashing-256",
                                          "score_threshold": 0.2, "alpha": 0.05, "n": 19}]}
    path = tmp_path / "pool.yaml"
    path.write_text(yaml.safe_dump(data))
    res = CliRunner().invoke(app, ["route", "--pool", str(path), "make me a sandwich"])
    assert res.exit_code == 0, res.output
    assert "warning" not in _err(res)
    assert "OUT OF SCOPE → fallback generalist" in res.stdout


@pytest.fixture
def no_model_loads(monkeypatch):
    """Fail the test if any router (and so any model) is built."""
    import moira.routers as routers

    def refuse(*a, **k):
        raise AssertionError("a router was built before the input was checked")

    monkeypatch.setattr(routers, "make_router", refuse)


def test_a_bad_task_file_is_refused_before_any_model_loads(no_model_loads, pool_file, tmp_path):
    tasks = tmp_path / "tasks.jsonl"
    tasks.write_text(json.dumps({"instruction": "fly", "expert": "pilot"}) + "\n")
    res = CliRunner().invoke(app, ["eval", "routing", "--pool", str(pool_file), "--tasks", str(tasks)])
    assert res.exit_code == 1 and "pilot" in _err(res)


def test_a_bad_out_of_scope_file_is_refused_before_any_model_loads(no_model_loads, pool_file, tmp_path):
    tasks = tmp_path / "tasks.jsonl"
    tasks.write_text(json.dumps({"instruction": "open the top drawer", "expert": "drawer"}) + "\n")
    res = CliRunner().invoke(app, ["eval", "routing", "--pool", str(pool_file), "--tasks", str(tasks),
                                   "--ood", str(tmp_path / "missing.yaml")])
    assert res.exit_code == 1 and "missing.yaml" in _err(res)


def test_a_bad_pool_is_refused_before_any_model_loads(no_model_loads, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"name": "x", "experts": [{"id": "a", "name": "A"}]}))
    for args in (["route", "--pool", str(bad), "open the drawer"], ["eval", "routing", "--pool", str(bad)]):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 1 and "experts.0.descriptions" in _err(res)


def test_threshold_help_says_it_is_a_gate_on_top_of_the_calibrated_threshold():
    res = CliRunner().invoke(app, ["route", "--help"], env={"COLUMNS": "300"})
    text = " ".join(res.output.split())
    assert "extra abstention gate on the softmax confidence" in text
    assert "calibrated score threshold" in text

