import os

import pytest

# Tests never reach a hub; every model loads from an installed package.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    # Embedding caches and other on-disk state go to a per-session temp folder.
    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "moira-cache"))
