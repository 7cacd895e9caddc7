"""The torch-free embedding path: the bundled MiniLM exported to ONNX gives sentence-transformers'
embeddings within 1e-5 cosine, routes the built-in pools exactly as before, keeps its cache honest,
and lets `moira route` run without importing torch, sentence-transformers or transformers."""

import json
import subprocess
import sys

import numpy as np
import pytest

from moira.encoders import SentenceTransformerEncoder
from moira.experts import builtin_pool_names, load_pool
from moira.onnx_encoder import EXPORT_TOLERANCE, ONNX_FILE, OnnxEncoder, _cache_is_valid
from moira.routers import make_router
from moira.tasks import default_task_set, load_task_set

pytestmark = pytest.mark.integration

# 1 to over 256 tokens (the longest is cut at max_seq_length, as sentence-transformers cuts it),
# case, accents, punctuation and surrounding spaces.
TEXTS = [
    "a",
    "Open the drawer.",
    "   turn on the stove   ",
    "PUT THE BLACK BOWL ON THE PLATE",
    "naïve café: lève la tasse",
    "pick up the alphabet soup and the cream cheese box and place them in the basket",
    " ".join(["slide the plate into the goal and push the puck back"] * 10),
    " ".join(["open the top drawer of the wooden cabinet"] * 60),
]


@pytest.fixture(scope="module")
def st():
    return SentenceTransformerEncoder()


@pytest.fixture(scope="module")
def onnx(tmp_path_factory):
    # The session's cache folder (tests/conftest.py), so that the export made here is the one the
    # `moira route` subprocesses below find.
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MOIRA_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "moira-cache"))
        return OnnxEncoder()


def _cosine_error(a, b):
    return 1.0 - np.sum(a * b, axis=1)


def test_embeddings_equal_sentence_transformers_within_1e5_cosine(st, onnx):
    want = st.encode(TEXTS)
    for got in (onnx.encode(TEXTS), np.vstack([onnx.encode([t]) for t in TEXTS])):
        assert got.shape == want.shape and got.dtype == np.float32
        assert np.max(np.abs(_cosine_error(got, want))) <= EXPORT_TOLERANCE
        assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)


def test_the_onnx_encoder_keeps_the_models_name(st, onnx):
    # Calibration records and cached embeddings are keyed by it: one model, two runtimes.
    assert onnx.name == st.name == "st:all-MiniLM-L6-v2" and onnx.dim == st.dim == 384


def _builtin_decisions(encoder):
    out = {}
    for name in builtin_pool_names():
        pool = load_pool(name)
        # The pool's default embedding router: its own default, or its cascade's MiniLM stage. No disk
        # cache: it is keyed by the model's name, which both paths share.
        router = make_router("embedding", pool, encoder=encoder, cache=False)
        texts = sorted({it.instruction for pert in (False, True)
                        for it in load_task_set(default_task_set(pool), pool, perturbed=pert)})
        out[name] = router.route_batch(texts)
    return out


def test_builtin_default_routers_decide_alike_on_both_paths(st, onnx):
    # The embedding router of every built-in pool's default (the cascade's MiniLM stage on LIBERO,
    # which alone decides abstention and which instructions reach the LM), on the catalogue's
    # originals and rephrasings: the same pick, flags and abstentions as with sentence-transformers.
    a, b = _builtin_decisions(st), _builtin_decisions(onnx)
    for name in a:
        for x, y in zip(a[name], b[name], strict=True):
            assert (x.expert_id, x.abstained, x.flags) == (y.expert_id, y.abstained, y.flags), (name, x.instruction)
            # The fused score sums up to three cosines, each within ~1e-6 of the other path's.
            assert abs(x.top_score - y.top_score) < 1e-4


def test_a_corrupt_cache_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path))
    first = OnnxEncoder()
    v = first.encode(["open the drawer"])
    onnx_file = first.folder / ONNX_FILE
    data = bytearray(onnx_file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    onnx_file.write_bytes(bytes(data))
    again = OnnxEncoder()  # the marker's checksum no longer matches: exported anew
    assert onnx_file.read_bytes() != bytes(data)
    assert _cache_is_valid(again.folder)
    assert np.array_equal(again.encode(["open the drawer"]), v)


_PROBE = """
import json, sys
from moira.cli.main import app
try:
    app({args!r})
except SystemExit as e:
    code = e.code
heavy = [m for m in ("torch", "sentence_transformers", "transformers") if m in sys.modules]
print(json.dumps({{"code": code, "heavy": heavy}}), file=sys.stderr)
"""


@pytest.mark.parametrize("args", [
    ["route", "--pool", "metaworld", "--json", "open the drawer"],
    ["route", "--pool", "gr1-embodiments", "--json", "pick up the can and place it in the bin of the same color"],
    # The LIBERO default is the novelty-gated cascade: MiniLM decides an instruction this close to an example.
    ["route", "--pool", "libero-spatial-goal", "--json", "put the black bowl on the plate"],
], ids=["metaworld", "gr1", "libero-cascade"])
def test_route_imports_neither_torch_nor_sentence_transformers(args, onnx):
    # `onnx` made the export cache this run's MOIRA_CACHE_DIR points at (the subprocess inherits it).
    res = subprocess.run([sys.executable, "-c", _PROBE.format(args=args)], capture_output=True, text=True, timeout=300)
    probe = json.loads(res.stderr.strip().splitlines()[-1])
    assert probe["code"] in (0, None), res.stderr
    assert probe["heavy"] == [], res.stderr
    d = json.loads(res.stdout)
    assert d["outcome"] == "routed"
    if d["router"].startswith("cascade"):
        assert "embedding-decided" in d["flags"]


def test_an_export_that_fails_its_check_is_not_cached(tmp_path, monkeypatch):
    from moira import onnx_encoder
    from moira.onnx_encoder import ExportCheckError

    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(onnx_encoder, "EXPORT_TOLERANCE", -1.0)  # no export can pass: every one is refused
    with pytest.raises(ExportCheckError, match="differs from its PyTorch model"):
        OnnxEncoder()
    assert [p.name for p in (tmp_path / "onnx").iterdir()] == []
