import importlib.util
import os

import pytest

# The LeRobot tests run in their own environment (.venv-lerobot, `make setup-lerobot`); the core
# environment has no LeRobot, so there they are not collected at all.
collect_ignore = [] if importlib.util.find_spec("lerobot") is not None else ["lerobot_experts"]

# Tests never reach a hub; every model loads from an installed package.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    # Embedding caches and other on-disk state go to a per-session temp folder.
    monkeypatch.setenv("MOIRA_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "moira-cache"))
