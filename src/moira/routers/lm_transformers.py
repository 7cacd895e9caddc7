"""The local LM backend: a causal LM through transformers, with prefix key-value caching.

``TransformersLM`` runs a prompt's static prefix once, keeps its key-value cache (an LRU keyed by
the prefix text) and, per query, runs only the query's tokens on top of it, cropping the cache back
afterwards so the stored prefix is never changed. That is why a ``score`` query costs about the
same with 2 and with 32 experts in the prompt. ``load_causal_lm`` loads a model folder or GGUF
file from disk once per process.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from moira.errors import InputError, MissingDependencyError

__all__ = ["TransformersLM", "load_causal_lm"]


# -- loading local models, once per process ------------------------------------------------------
_MODELS: dict[tuple[str, str | None, str], tuple[Any, Any]] = {}
_LOAD_LOCK = threading.Lock()


def model_target(path: str | Path, gguf_file: str | None = None) -> tuple[Path, str | None, Path]:
    """(folder, GGUF file name or None, the file or folder to load) of a local LM; a missing one is refused
    here, before anything is loaded."""
    p = Path(path)
    if p.suffix == ".gguf" and gguf_file is None:
        p, gguf_file = p.parent, p.name
    target = p / gguf_file if gguf_file else p
    if not target.exists():
        raise InputError(
            f"no language model at {target}: pass a local Hugging Face model folder, a .gguf file, "
            "or leave `model` unset for the bundled SmolLM2-135M-Instruct"
        )
    return p, gguf_file, target


def load_causal_lm(path: str | Path, gguf_file: str | None = None, device: str = "cpu") -> tuple[Any, Any]:
    """(model, tokenizer) of a local causal LM, loaded once per process and cached by path.

    Args:
        path: a Hugging Face model folder, a folder holding ``gguf_file``, or a ``.gguf`` file.
        gguf_file: the GGUF file name inside ``path`` (transformers dequantises it to fp32).
        device: torch device; fp32 on CPU (the router's models are small, and fp32 keeps scores
            reproducible).
    """
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    p, gguf_file, target = model_target(path, gguf_file)
    key = (str(p.resolve()), gguf_file, device)
    with _LOAD_LOCK:
        if key in _MODELS:
            return _MODELS[key]
        if gguf_file:
            from moira.errors import require_package

            require_package("gguf", purpose="loading GGUF language models")
        kw: dict[str, Any] = {"gguf_file": gguf_file} if gguf_file else {}
        try:
            if gguf_file:
                model, tok = load_gguf_cached(target)
            else:
                tok = AutoTokenizer.from_pretrained(str(p), local_files_only=True, **kw)
                model = AutoModelForCausalLM.from_pretrained(
                    str(p), local_files_only=True, dtype=torch.float32, **kw
                )
        except (OSError, ValueError) as err:
            raise MissingDependencyError(
                f"could not load the causal LM at {target} from disk ({err}); pass a local folder with "
                "config.json and weights, or a .gguf file"
            ) from None
        model.to(device).eval()
        _MODELS[key] = (model, tok)
        return model, tok


# -- the converted-weights cache of GGUF files --------------------------------------------------
# transformers dequantises a GGUF file at every load (about 25 s for SmolLM2-135M here, 99 s on a
# loaded machine). The dequantised fp32 model is written once as safetensors into the user cache,
# in a folder named by the GGUF file's sha256, so a second start reads plain tensors in seconds.
# The folder is written whole into a temporary folder and renamed into place (atomic: a reader
# never sees half a cache); its ``moira-cache.json`` records each file's size and sha256, checked
# at every load, so a corrupt or truncated file is detected and the cache rebuilt from the GGUF.
CACHE_MARKER = "moira-cache.json"
CACHE_FORMAT = 1


def gguf_cache_folder(gguf: Path) -> Path:
    """Where the converted weights of ``gguf`` live: ``<cache>/lm/<sha256 of the file>``."""
    from moira.assets import cache_dir

    from moira.provenance import sha256_file

    return cache_dir("lm") / sha256_file(gguf)[:32]


def _cache_is_valid(folder: Path) -> bool:
    from moira.verified_cache import folder_is_intact

    return folder_is_intact(folder, CACHE_MARKER, CACHE_FORMAT)


def convert_gguf(gguf: Path) -> tuple[Any, Any]:
    """(model, tokenizer) dequantised from a GGUF file by transformers (the slow path)."""
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    kw = {"gguf_file": gguf.name, "local_files_only": True}
    tok = AutoTokenizer.from_pretrained(str(gguf.parent), **kw)
    return AutoModelForCausalLM.from_pretrained(str(gguf.parent), dtype=torch.float32, **kw), tok


def load_gguf_cached(gguf: Path) -> tuple[Any, Any]:
    """(model, tokenizer) of a GGUF file, through the converted-weights cache (built on first use,
    rebuilt when a file of it is missing or corrupt). ``MOIRA_LM_CACHE=0`` bypasses the cache."""
    import os
    import shutil
    import tempfile

    import torch
    from transformers import AutoModelForCausalLM

    def from_gguf() -> tuple[Any, Any]:
        return convert_gguf(gguf)

    if os.environ.get("MOIRA_LM_CACHE", "1") == "0":
        return from_gguf()
    folder = gguf_cache_folder(gguf)
    if _cache_is_valid(folder):
        from transformers import PreTrainedTokenizerFast

        # The fast tokenizer class directly: AutoTokenizer's class resolution costs ~2 s here.
        tok = PreTrainedTokenizerFast.from_pretrained(str(folder), local_files_only=True)
        model = AutoModelForCausalLM.from_pretrained(str(folder), local_files_only=True, dtype=torch.float32)
        return model, tok
    model, tok = from_gguf()
    tmp = Path(tempfile.mkdtemp(prefix=folder.name + ".tmp-", dir=folder.parent))
    try:
        # transformers refuses save_pretrained on a GGUF-loaded model ("quantized ... not
        # serializable"); its tensors are plain fp32 after dequantisation, so they are written
        # directly (save_model keeps one copy of tied weights), beside a config without the GGUF origin.
        from safetensors.torch import save_model

        config = model.config.to_dict()
        config.pop("quantization_config", None)
        config.pop("_name_or_path", None)
        type(model.config).from_dict(config).save_pretrained(str(tmp))
        save_model(model, str(tmp / "model.safetensors"))
        tok.save_pretrained(str(tmp))
        from moira.verified_cache import write_marker

        write_marker(tmp, CACHE_MARKER, CACHE_FORMAT, gguf=str(gguf))
        if folder.exists():
            shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk: run uncached, never fail the load
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return model, tok


# -- local transformers backend -----------------------------------------------------------------
@dataclass
class _Prefix:
    """One cached static prompt part."""

    ids: list[int]
    # The model's key-value cache after ``ids`` (batch 1); cropped back to len(ids) after each use.
    cache: Any
    # log-softmax of the next-token logits after ``ids``: (V,)
    next_logprobs: Any


def _crop(cache: Any, length: int) -> None:
    """Cut ``cache`` back to ``length`` tokens (a negative count means "remove that many" in every
    transformers version that has ``DynamicCache.crop``)."""
    extra = cache.get_seq_length() - length
    if extra > 0:
        cache.crop(-extra)


class TransformersLM:
    """A local causal LM through transformers, with prefix key-value caching.

    A model given by path is loaded on first use, not when the backend is made (a missing path is
    refused at once): a cascade whose embedding stage decides an instruction never loads its LM.

    Args:
        model: a model folder or ``.gguf`` file path (loaded once per process, on first use), or a
            loaded ``PreTrainedModel`` (tests pass a tiny randomly initialised one).
        tokenizer: the tokenizer when ``model`` is an object.
        gguf_file: GGUF file name inside the ``model`` folder.
        device: torch device string.
        max_prefixes: how many static prefixes keep their key-value cache (LRU); leave-one-out
            evaluation needs one per distinct excluded task and expert ordering.
        label: display name (default: the path's last part).
    """

    def __init__(
        self,
        model: Any,
        tokenizer: Any = None,
        gguf_file: str | None = None,
        device: str = "cpu",
        max_prefixes: int = 128,
        label: str | None = None,
    ):
        self._lock = threading.RLock()
        self._model: Any = None
        self._tokenizer: Any = None
        self._source: tuple[Path, str | None] | None = None
        if isinstance(model, str | Path):
            model_target(model, gguf_file)  # a missing model fails now; loading waits for first use
            self._source = (Path(model), gguf_file)
            self.name = label or Path(model).name
        else:
            if tokenizer is None:
                raise InputError("TransformersLM(model=<object>) needs its tokenizer too")
            self._set(model, tokenizer)
            self.name = label or type(model).__name__
        self.device = device
        self.max_prefixes = max_prefixes
        self._prefixes: OrderedDict[str, _Prefix] = OrderedDict()
        self._batches: OrderedDict[tuple[str, ...], Any] = OrderedDict()
        self._label_ids: dict[str, list[int]] = {}

    def _set(self, model: Any, tokenizer: Any) -> None:
        # transformers renamed `past_key_values` to `cache` (5.x deprecates the old name).
        import inspect

        params = inspect.signature(model.forward).parameters
        self._cache_kw = "cache" if "cache" in params else "past_key_values"
        self._tokenizer = tokenizer
        self._model = model  # last: a loaded model means everything else is set

    def _load(self) -> None:
        if self._model is None:
            with self._lock:
                if self._model is None:
                    assert self._source is not None
                    path, gguf_file = self._source
                    self._set(*load_causal_lm(path, gguf_file=gguf_file, device=self.device))

    @property
    def loaded(self) -> bool:
        """Whether the model is in memory (a model given by path loads on first use)."""
        return self._model is not None

    @property
    def model(self) -> Any:
        """The causal LM (loaded now if it was given by path and not used yet)."""
        self._load()
        return self._model

    @property
    def tokenizer(self) -> Any:
        """Its tokenizer (loaded with the model)."""
        self._load()
        return self._tokenizer

    # -- tokens ----------------------------------------------------------------------------------
    def encode(self, text: str, first: bool = False) -> list[int]:
        """Token ids of ``text``; ``first`` adds the BOS token when the tokenizer asks for one."""
        ids = list(self.tokenizer(text, add_special_tokens=False)["input_ids"])
        bos = getattr(self.tokenizer, "bos_token_id", None)
        if first and bos is not None and getattr(self.tokenizer, "add_bos_token", False):
            ids = [bos, *ids]
        return ids

    def label_ids(self, label: str) -> list[int]:
        """Token ids of an answer label as it follows "Answer:" (with its leading space)."""
        if label not in self._label_ids:
            self._label_ids[label] = self.encode(" " + label)
        return self._label_ids[label]

    def single_token_labels(self, labels: Sequence[str]) -> bool:
        return all(len(self.label_ids(lab)) == 1 for lab in labels)

    # -- forward passes --------------------------------------------------------------------------
    def _forward(self, ids: Sequence[int], cache: Any, last_only: bool = False) -> Any:
        """Run ``ids`` on top of ``cache`` (mutated: callers crop), return (T, V) log-probs, or
        (1, V) for the last position only (skips the vocabulary projection of the others)."""
        import torch

        x = torch.tensor([list(ids)], dtype=torch.long, device=self.device)
        kw = {"logits_to_keep": 1} if last_only else {}
        out = self.model(input_ids=x, use_cache=True, **{self._cache_kw: cache}, **kw)
        return torch.log_softmax(out.logits[0].float(), dim=-1)

    def _prefix(self, text: str) -> _Prefix:
        """The cached state after ``text`` (computed on first use)."""
        import torch
        from transformers import DynamicCache

        hit = self._prefixes.get(text)
        if hit is not None:
            self._prefixes.move_to_end(text)
            return hit
        ids = self.encode(text, first=True)
        if not ids:
            raise InputError("the static prompt prefix is empty")
        cache = DynamicCache()
        with torch.inference_mode():
            lp = self._forward(ids, cache)
        state = _Prefix(ids=ids, cache=cache, next_logprobs=lp[-1])
        self._prefixes[text] = state
        while len(self._prefixes) > self.max_prefixes:
            self._prefixes.popitem(last=False)
        return state

    def label_logprobs(self, prefix: str, queries: Sequence[str], labels: Sequence[str]) -> np.ndarray:
        import torch

        out = np.zeros((len(queries), len(labels)), dtype=np.float64)
        label_ids = [self.label_ids(lab) for lab in labels]
        with self._lock, torch.inference_mode():
            state = self._prefix(prefix)
            n0 = len(state.ids)
            for i, q in enumerate(queries):
                q_ids = self.encode(q)
                try:
                    lp = self._forward(q_ids, state.cache, last_only=True)[-1] if q_ids else state.next_logprobs
                    n1 = n0 + len(q_ids)
                    for j, ids in enumerate(label_ids):
                        total = float(lp[ids[0]])
                        if len(ids) > 1:  # multi-token label: score its remaining tokens in one pass
                            tail = self._forward(ids[:-1], state.cache)
                            total += float(sum(tail[t, ids[t + 1]] for t in range(len(ids) - 1)))
                            _crop(state.cache, n1)
                        out[i, j] = total
                finally:
                    _crop(state.cache, n0)
        return out

    def _batch_cache(self, prefixes: tuple[str, ...]) -> tuple[Any, Any, list[int]]:
        """A left-padded batch cache over several prefixes: (cache, pad mask (P, Lmax), lengths)."""
        import torch
        from transformers import DynamicCache

        hit = self._batches.get(prefixes)
        if hit is not None:
            self._batches.move_to_end(prefixes)
            return hit
        states = [self._prefix(p) for p in prefixes]
        lengths = [len(s.ids) for s in states]
        lmax = max(lengths)
        layers = []
        for layer in range(len(states[0].cache.layers)):
            ks, vs = [], []
            for s in states:
                k, v = s.cache.layers[layer].keys, s.cache.layers[layer].values  # (1, H, L, D)
                pad = lmax - k.shape[-2]
                if pad:
                    z = k.new_zeros((1, k.shape[1], pad, k.shape[-1]))
                    k, v = torch.cat([z, k], dim=-2), torch.cat([z, v], dim=-2)
                ks.append(k)
                vs.append(v)
            layers.append((torch.cat(ks, dim=0), torch.cat(vs, dim=0)))
        cache = DynamicCache(ddp_cache_data=layers)
        mask = torch.zeros((len(states), lmax), dtype=torch.long, device=self.device)
        for r, n in enumerate(lengths):
            mask[r, lmax - n:] = 1
        entry = (cache, mask, lengths)
        self._batches[prefixes] = entry
        while len(self._batches) > 8:
            self._batches.popitem(last=False)
        return entry

    def continuation_logprobs(
        self, prefixes: Sequence[str], continuation: str, chunk: int = 64
    ) -> list[np.ndarray]:
        """Per-token log-probs of ``continuation`` after each prefix, the prefixes run as one batch
        (chunks of ``chunk``) over their cached, left-padded key-value states."""
        import torch

        ids = self.encode(continuation)
        if not ids:
            raise InputError("the continuation to score is empty")
        results: list[np.ndarray] = []
        with self._lock, torch.inference_mode():
            for start in range(0, len(prefixes), chunk):
                group = tuple(prefixes[start:start + chunk])
                cache, pad_mask, lengths = self._batch_cache(group)
                lmax = pad_mask.shape[1]
                b, t = len(group), len(ids)
                x = torch.tensor([ids] * b, dtype=torch.long, device=self.device)
                mask = torch.cat([pad_mask, pad_mask.new_ones((b, t))], dim=1)
                pos = torch.tensor([[n + j for j in range(t)] for n in lengths], device=self.device)
                try:
                    out = self.model(input_ids=x, attention_mask=mask, position_ids=pos, use_cache=True,
                                     **{self._cache_kw: cache})
                finally:
                    _crop(cache, lmax)
                lp = torch.log_softmax(out.logits.float(), dim=-1)  # (B, T, V)
                tgt = torch.tensor(ids[1:], device=self.device)
                for r, p in enumerate(group):
                    first = self._prefix(p).next_logprobs[ids[0]].reshape(1)
                    rest = lp[r, :-1].gather(1, tgt[:, None])[:, 0] if t > 1 else first[:0]
                    results.append(torch.cat([first, rest]).double().cpu().numpy())
        return results

    def full_logprobs(self, text_parts: Sequence[str]) -> Any:
        """(T, V) log-probs of the concatenated tokens of ``text_parts`` in one uncached pass (tests,
        and the check that the cached path gives the same numbers)."""
        import torch

        ids = self.encode(text_parts[0], first=True)
        for part in text_parts[1:]:
            ids += self.encode(part)
        with torch.inference_mode():
            x = torch.tensor([ids], dtype=torch.long, device=self.device)
            return torch.log_softmax(self.model(input_ids=x).logits[0].float(), dim=-1), ids

    def chat_parts(self, system: str, prefix: str) -> tuple[str, str]:
        """(static text, text after the query) of a chat turn whose user message is prefix + query,
        rendered with the tokenizer's chat template (plain text when it has none)."""
        marker = "\x00QUERY\x00"
        template = getattr(self.tokenizer, "chat_template", None)
        if template:
            msgs = [{"role": "system", "content": system}, {"role": "user", "content": prefix + marker}]
            text = self.tokenizer.apply_chat_template(msgs, tokenize=False, add_generation_prompt=True)
            if isinstance(text, str) and text.count(marker) == 1:
                head, tail = text.split(marker)
                return head, tail
        return f"{system}\n\n{prefix}", "\n"

    def generate(
        self, system: str, prefix: str, query: str, max_new_tokens: int = 48, stop: Sequence[str] = ()
    ) -> str:
        import torch

        head, tail = self.chat_parts(system, prefix)
        eos = {i for i in [getattr(self.tokenizer, "eos_token_id", None)] if i is not None}
        for tok_text in ("<|im_end|>", "<|endoftext|>"):
            tid = self.tokenizer.convert_tokens_to_ids(tok_text) if hasattr(self.tokenizer, "convert_tokens_to_ids") else None
            if isinstance(tid, int) and tid != getattr(self.tokenizer, "unk_token_id", None):
                eos.add(tid)
        with self._lock, torch.inference_mode():
            state = self._prefix(head)
            n0 = len(state.ids)
            out_ids: list[int] = []
            try:
                step = self.encode(query + tail)
                for _ in range(max_new_tokens):
                    lp = self._forward(step, state.cache, last_only=True)[-1] if step else state.next_logprobs
                    nxt = int(torch.argmax(lp))
                    if nxt in eos:
                        break
                    out_ids.append(nxt)
                    text = self.tokenizer.decode(out_ids, skip_special_tokens=True)
                    if any(s in text for s in stop):
                        break
                    step = [nxt]
            finally:
                _crop(state.cache, n0)
        text = self.tokenizer.decode(out_ids, skip_special_tokens=True)
        for s in stop:
            text = text.split(s)[0]
        return text.strip()
