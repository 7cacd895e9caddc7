"""An OpenAI-compatible HTTP backend (vLLM, llama.cpp server, Ollama) for the prompt router.

- ``score`` mode: ``POST /v1/completions`` with ``max_tokens: 1`` and ``logprobs: N``; a label's
  log-probability is read from the first position's ``top_logprobs`` (labels outside the top N get
  the smallest returned value minus one, so they rank last).
- ``channel`` mode: ``POST /v1/completions`` with ``echo: true``, ``logprobs: 1`` and ``max_tokens:
  1``; the prompt tokens' ``token_logprobs`` after the prefix's end (by ``text_offset``) are the
  continuation's. vLLM supports this; llama.cpp's server and Ollama do not echo prompt tokens.
- ``generate`` mode: ``POST /v1/chat/completions``, greedy (``temperature: 0``).

The server does its own prefix caching (vLLM's automatic prefix caching, llama.cpp's slot cache).
Every request failure becomes an ``EndpointError`` naming the URL and what to do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from moira.errors import EndpointError

__all__ = ["OpenAIBackend"]


class OpenAIBackend:
    """An LM behind an OpenAI-compatible server.

    Args:
        endpoint: the server's base URL, e.g. ``http://localhost:8000`` or ``http://localhost:8000/v1``.
        model: the model name the server knows (vLLM: the served model name; Ollama: e.g.
            ``smollm2:1.7b``). None asks ``GET /v1/models`` and takes the first.
        api_key: sent as a bearer token when given (most local servers ignore it).
        timeout: seconds per request.
        top_logprobs: how many alternatives to ask for in ``score`` mode (vLLM's default cap is 20).
        transport: an ``httpx`` transport (tests pass ``httpx.MockTransport``).
    """

    def __init__(
        self,
        endpoint: str,
        model: str | None = None,
        api_key: str | None = None,
        timeout: float = 30.0,
        top_logprobs: int = 20,
        transport: Any = None,
    ):
        import httpx

        base = endpoint.rstrip("/")
        if not base.startswith(("http://", "https://")):
            from moira.errors import InputError

            raise InputError(f"endpoint must be an http(s) URL, got {endpoint!r} (e.g. http://localhost:8000)")
        self.base = base if base.endswith("/v1") else base + "/v1"
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._client = httpx.Client(timeout=timeout, headers=headers, transport=transport)
        self.top_logprobs = top_logprobs
        self._model = model
        self.name = f"openai:{model or '?'}@{self.base}"

    # -- HTTP --------------------------------------------------------------------------------------
    def _request(self, method: str, path: str, body: dict | None = None) -> dict:
        import httpx

        url = self.base + path
        try:
            r = self._client.request(method, url, json=body)
        except httpx.TimeoutException:
            raise EndpointError(
                f"the LM endpoint {url} did not answer in time; check the server is running and not "
                "overloaded, or raise the timeout"
            ) from None
        except httpx.HTTPError as err:
            raise EndpointError(
                f"cannot reach the LM endpoint {url} ({type(err).__name__}: {err}); start the server "
                "(e.g. `vllm serve HuggingFaceTB/SmolLM2-1.7B-Instruct`, `llama-server -m model.gguf`, "
                "`ollama serve`) or pass the right --endpoint"
            ) from None
        if r.status_code >= 400:
            snippet = r.text[:300].replace("\n", " ")
            raise EndpointError(f"the LM endpoint {url} answered HTTP {r.status_code}: {snippet}")
        try:
            data = r.json()
        except ValueError:
            raise EndpointError(f"the LM endpoint {url} did not answer JSON: {r.text[:200]!r}") from None
        if not isinstance(data, dict):
            raise EndpointError(f"the LM endpoint {url} answered {type(data).__name__}, expected an object")
        return data

    @property
    def model(self) -> str:
        """The served model's name (asked from ``/v1/models`` once when not given)."""
        if self._model is None:
            data = self._request("GET", "/models")
            try:
                self._model = str(data["data"][0]["id"])
            except (KeyError, IndexError, TypeError):
                raise EndpointError(
                    f"{self.base}/models lists no model; pass the model name the server serves"
                ) from None
            self.name = f"openai:{self._model}@{self.base}"
        return self._model

    def _choices(self, data: dict, url: str) -> list[dict]:
        ch = data.get("choices")
        if not isinstance(ch, list) or not ch:
            raise EndpointError(f"the LM endpoint {url} answered without choices: {str(data)[:200]}")
        return ch

    # -- LMBackend ---------------------------------------------------------------------------------
    def label_logprobs(self, prefix: str, queries: Sequence[str], labels: Sequence[str]) -> np.ndarray:
        from moira.routers.lm import require_logprob_support

        body = {"model": self.model, "prompt": [prefix + q for q in queries], "max_tokens": 1,
                "temperature": 0.0, "logprobs": self.top_logprobs}
        data = self._request("POST", "/completions", body)
        choices = sorted(self._choices(data, self.base + "/completions"), key=lambda c: c.get("index", 0))
        out = np.zeros((len(queries), len(labels)), dtype=np.float64)
        for i, c in enumerate(choices[: len(queries)]):
            top = ((c.get("logprobs") or {}).get("top_logprobs") or [None])[0]
            if not isinstance(top, dict) or not top:
                raise require_logprob_support("top_logprobs", self.base + "/completions")
            # Several spellings of one label (" A", "A") add up.
            floor = min(top.values()) - 1.0
            for j, lab in enumerate(labels):
                hits = [lp for tok, lp in top.items() if tok.strip() == lab]
                out[i, j] = float(np.logaddexp.reduce(hits)) if hits else floor
        if len(choices) < len(queries):
            raise EndpointError(f"{self.base}/completions answered {len(choices)} choices for {len(queries)} prompts")
        return out

    def continuation_logprobs(self, prefixes: Sequence[str], continuation: str) -> list[np.ndarray]:
        from moira.routers.lm import require_logprob_support

        body = {"model": self.model, "prompt": [p + continuation for p in prefixes], "max_tokens": 1,
                "temperature": 0.0, "logprobs": 1, "echo": True}
        data = self._request("POST", "/completions", body)
        choices = sorted(self._choices(data, self.base + "/completions"), key=lambda c: c.get("index", 0))
        if len(choices) < len(prefixes):
            raise EndpointError(f"{self.base}/completions answered {len(choices)} choices for {len(prefixes)} prompts")
        out = []
        for p, c in zip(prefixes, choices, strict=False):
            lp = c.get("logprobs") or {}
            offs, vals = lp.get("text_offset"), lp.get("token_logprobs")
            if not offs or not vals:
                raise require_logprob_support("echoed prompt log-probabilities", self.base + "/completions")
            end = len(p) + len(continuation)
            # Tokens that start inside the continuation; the one generated token starts at its end.
            mine = [v for o, v in zip(offs, vals, strict=False) if len(p) <= o < end and v is not None]
            if not mine:
                raise require_logprob_support("echoed prompt log-probabilities", self.base + "/completions")
            out.append(np.asarray([v if math.isfinite(v) else -1e9 for v in mine], dtype=np.float64))
        return out

    def generate(
        self, system: str, prefix: str, query: str, max_new_tokens: int = 48, stop: Sequence[str] = ()
    ) -> str:
        body: dict[str, Any] = {
            "model": self.model,
            "messages": [{"role": "system", "content": system}, {"role": "user", "content": prefix + query}],
            "max_tokens": max_new_tokens,
            "temperature": 0.0,
        }
        if stop:
            body["stop"] = list(stop)[:4]  # the OpenAI API allows at most four
        data = self._request("POST", "/chat/completions", body)
        msg = self._choices(data, self.base + "/chat/completions")[0].get("message") or {}
        text = msg.get("content")
        if not isinstance(text, str):
            raise EndpointError(f"{self.base}/chat/completions answered without message content")
        for s in stop:
            text = text.split(s)[0]
        return text.strip()

    def close(self) -> None:
        self._client.close()
