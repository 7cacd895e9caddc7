"""The converted-weights cache of GGUF language models: built once, read on later starts,
detected and rebuilt when a file of it is corrupt (a tiny Llama stands in for the GGUF model)."""

from __future__ import annotations

import json

import pytest
import torch

from moira.routers import lm_transformers as lmt
from moira.testing.lm import tiny_causal_lm


@pytest.fixture
def fake_gguf(tmp_path, monkeypatch):
    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("MOIRA_LM_CACHE", raising=False)
    gguf = tmp_path / "model.gguf"
    gguf.write_bytes(b"GGUF fake model bytes")
    conversions = []

    def convert(path):
        conversions.append(path)
        lm = tiny_causal_lm(seed=3)
        return lm.model, lm.tokenizer

    monkeypatch.setattr(lmt, "convert_gguf", convert)
    return gguf, conversions


def _logits(model, tok):
    ids = torch.tensor([tok("open the drawer")["input_ids"]])
    with torch.inference_mode():
        return model(input_ids=ids).logits


def test_second_load_reads_the_cache_and_gives_the_same_numbers(fake_gguf):
    gguf, conversions = fake_gguf
    m1, t1 = lmt.load_gguf_cached(gguf)
    folder = lmt.gguf_cache_folder(gguf)
    assert len(conversions) == 1 and (folder / "model.safetensors").is_file() and (folder / lmt.CACHE_MARKER).is_file()
    assert not [p for p in folder.parent.iterdir() if ".tmp-" in p.name]  # written atomically, no debris
    m2, t2 = lmt.load_gguf_cached(gguf)
    assert len(conversions) == 1  # read from disk, not converted again
    assert t2("open the drawer")["input_ids"] == t1("open the drawer")["input_ids"]
    torch.testing.assert_close(_logits(m2, t2), _logits(m1, t1), rtol=0, atol=0)


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "marker"])
def test_a_corrupt_cache_is_detected_and_rebuilt(fake_gguf, damage):
    gguf, conversions = fake_gguf
    m1, t1 = lmt.load_gguf_cached(gguf)
    weights = lmt.gguf_cache_folder(gguf) / "model.safetensors"
    data = bytearray(weights.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
        weights.write_bytes(bytes(data))
    elif damage == "truncate":
        weights.write_bytes(bytes(data[: len(data) // 3]))
    elif damage == "delete":
        weights.unlink()
    else:
        (weights.parent / lmt.CACHE_MARKER).write_text("{not json")
    assert not lmt._cache_is_valid(weights.parent)
    m2, t2 = lmt.load_gguf_cached(gguf)
    assert len(conversions) == 2  # rebuilt from the GGUF file
    assert lmt._cache_is_valid(weights.parent)
    torch.testing.assert_close(_logits(m2, t2), _logits(m1, t1), rtol=0, atol=0)
    lmt.load_gguf_cached(gguf)
    assert len(conversions) == 2


def test_the_cache_is_keyed_by_the_gguf_files_content(fake_gguf, tmp_path):
    gguf, _ = fake_gguf
    other = tmp_path / "other.gguf"
    other.write_bytes(b"GGUF another model")
    assert lmt.gguf_cache_folder(gguf) != lmt.gguf_cache_folder(other)
    same = tmp_path / "copy.gguf"
    same.write_bytes(gguf.read_bytes())
    assert lmt.gguf_cache_folder(gguf) == lmt.gguf_cache_folder(same)


def test_marker_records_every_file(fake_gguf):
    gguf, _ = fake_gguf
    lmt.load_gguf_cached(gguf)
    folder = lmt.gguf_cache_folder(gguf)
    marker = json.loads((folder / lmt.CACHE_MARKER).read_text())
    assert set(marker["files"]) == {p.name for p in folder.iterdir() if p.name != lmt.CACHE_MARKER}


def test_cache_can_be_bypassed(fake_gguf, monkeypatch):
    gguf, conversions = fake_gguf
    monkeypatch.setenv("MOIRA_LM_CACHE", "0")
    lmt.load_gguf_cached(gguf)
    lmt.load_gguf_cached(gguf)
    assert len(conversions) == 2 and not lmt.gguf_cache_folder(gguf).exists()
