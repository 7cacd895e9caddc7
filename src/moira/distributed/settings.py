"""What the Ray Serve application is built from: one settings record, shared by ``moira serve --ray``
and a Ray Serve config file's ``args`` (``serve run`` / ``serve deploy``), so every option of
``moira serve`` means the same thing in both. Ray-free (pydantic only)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["RaySettings"]


class RaySettings(BaseModel):
    """The application's options (every field a ``moira serve`` option of the same name)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # A built-in pool name, or a pool.yaml path that exists on every node (shared or copied).
    pool: str = "metaworld"
    regime: Literal["multi-lora", "disk-swap"] = "multi-lora"
    router: str | None = None
    device: str = "cpu"
    token: str | None = None
    max_batch: int = Field(default=64, ge=1)
    batch_window_ms: float = Field(default=0.0, ge=0.0)
    max_frame_bytes: int = Field(default=8 * 1024 * 1024, ge=1024)
    max_prompt_chars: int = Field(default=4096, ge=1)
    max_connections: int = Field(default=256, ge=1)
    max_episodes: int = Field(default=4096, ge=1)
    episode_timeout_s: float = Field(default=600.0, gt=0.0)
    route_cache: int = Field(default=4096, ge=0)
    cache_mb: float = Field(default=64.0, gt=0.0)
    # Adapters one expert replica holds at once (Ray Serve's max_num_models_per_replica); least
    # recently used out first.
    max_models_per_replica: int = Field(default=3, ge=1)
    # The ingress waits this long for an expert replica's answer (retrying a replica that died).
    expert_timeout_s: float = Field(default=10.0, gt=0.0)
    # Within a replica: the most requests one forward pass takes, and @serve.batch's wait (s).
    replica_max_batch: int = Field(default=64, ge=1)
    replica_batch_wait_s: float = Field(default=0.0, ge=0.0)

    @property
    def cache_bytes(self) -> int:
        return int(self.cache_mb * 1024 * 1024)
