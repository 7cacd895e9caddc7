"""The router's encoder: the ONNX path where it runs, sentence-transformers (with a warning) where it
cannot; an exporter that fails leaves nothing in the cache."""

import pytest

from moira import encoders, onnx_encoder
from moira.onnx_encoder import ExportCheckError, ExportError


@pytest.fixture
def fresh(monkeypatch):
    encoders.routing_encoder.cache_clear()
    yield
    encoders.routing_encoder.cache_clear()


@pytest.mark.parametrize("error", [ExportCheckError("differs by 1.07 in cosine"), ExportError("exporter failed")])
def test_a_failed_export_falls_back_to_sentence_transformers_with_a_warning(fresh, monkeypatch, error):
    st = object()

    def refuse(*a, **k):
        raise error

    monkeypatch.setattr(onnx_encoder, "OnnxEncoder", refuse)
    monkeypatch.setattr(encoders, "default_encoder", lambda model=None: st)
    with pytest.warns(RuntimeWarning, match="embedding with sentence-transformers instead"):
        assert encoders.routing_encoder() is st


def test_a_model_folder_goes_to_sentence_transformers(fresh, monkeypatch):
    asked = []
    monkeypatch.setattr(encoders, "default_encoder", lambda model=None: asked.append(model) or "st")
    assert encoders.routing_encoder("/models/mine") == "st" and asked == ["/models/mine"]


def test_an_exporter_that_raises_leaves_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path))
    model = tmp_path / "model"
    model.mkdir()
    (model / "model.safetensors").write_bytes(b"weights")

    def broken(model_dir, folder):
        (folder / "model.onnx").write_bytes(b"half a file")
        raise RuntimeError("unsupported operator")

    monkeypatch.setattr(onnx_encoder, "export_onnx", broken)
    with pytest.raises(ExportError, match="RuntimeError: unsupported operator"):
        onnx_encoder.ensure_export(model)
    assert [p.name for p in (tmp_path / "onnx").iterdir()] == []
