"""Language-model test doubles for the prompt and cascade routers.

- ``tiny_causal_lm()``: a randomly initialised two-layer Llama over a character vocabulary, a real
  ``TransformersLM`` that runs every transformers code path in milliseconds (its routing is random,
  its numbers real);
- ``KeywordLM``: a scripted, strongly biased ``LMBackend`` with no model at all. It reads the
  labelled expert list out of a ``score`` prompt, prefers the label whose description shares words
  with the instruction, and adds a strong bias towards label "A" (the failure measured on
  SmolLM2-135M); in ``channel`` mode it scores word overlap; in ``generate`` mode it cycles through
  scripted answers.
"""

from __future__ import annotations

import re

import numpy as np

from moira.routers.lm_transformers import TransformersLM

__all__ = ["KeywordLM", "tiny_causal_lm", "words"]


def tiny_causal_lm(seed: int = 0, layers: int = 2, hidden: int = 32) -> TransformersLM:
    """A randomly initialised two-layer Llama over a character vocabulary: the test double that
    runs every prompt-router code path in milliseconds (its routing is random, its numbers real)."""
    import string as _string

    import torch
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers
    from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    chars = sorted(set(_string.printable) - {"\x0b", "\x0c"})
    vocab = {"<unk>": 0, "<eos>": 1, **{c: i + 2 for i, c in enumerate(chars)}}
    tk = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    tk.decoder = decoders.Fuse()
    tok = PreTrainedTokenizerFast(tokenizer_object=tk, unk_token="<unk>", eos_token="<eos>")
    torch.manual_seed(seed)
    cfg = LlamaConfig(vocab_size=len(vocab), hidden_size=hidden, intermediate_size=2 * hidden,
                      num_hidden_layers=layers, num_attention_heads=4, num_key_value_heads=2,
                      max_position_embeddings=4096, eos_token_id=1, bos_token_id=None, pad_token_id=None)
    model = LlamaForCausalLM(cfg).eval()
    return TransformersLM(model, tok, label=f"tiny-llama-{seed}")


def words(text: str) -> set[str]:
    """Content words of ``text`` (lower case, a few stop words dropped)."""
    return set(re.findall(r"[a-z]+", text.lower())) - {"the", "and", "it", "on", "of", "a", "or", "to"}


class KeywordLM:
    """A scripted, strongly biased LM (see the module docstring).

    Args:
        bias: log-probability bonus of the first label in ``score`` mode.
        answers: scripted generations for ``generate`` mode, cycled (None: "Answer: A").
    """

    name = "keyword-lm"

    def __init__(self, bias: float = 4.0, answers: list[str] | None = None):
        self.bias = bias
        self.answers = answers  # scripted generations, cycled
        self.prefixes: list[str] = []
        self.calls = 0

    def _experts(self, prefix: str) -> dict[str, str]:
        return dict(re.findall(r"^([A-Z]{1,2})\. (.*)$", prefix, flags=re.M))

    def label_logprobs(self, prefix, queries, labels):
        self.prefixes.append(prefix)
        listed = self._experts(prefix)
        out = np.zeros((len(queries), len(labels)))
        for i, q in enumerate(queries):
            instr = q.split("Instruction:")[-1]
            for j, lab in enumerate(labels):
                out[i, j] = 1.5 * len(words(instr) & words(listed.get(lab, ""))) + (self.bias if j == 0 else 0.0)
        return out - 10.0

    def continuation_logprobs(self, prefixes, continuation):
        self.calls += 1
        n = len(continuation.split())
        return [np.full(n, -3.0 + len(words(continuation) & words(p)) / n + (0.1 if k == 0 else 0.0))
                for k, p in enumerate(prefixes)]

    def generate(self, system, prefix, query, max_new_tokens=48, stop=()):
        self.prefixes.append(prefix)
        answers = self.answers or ["Answer: A"]
        text = answers[self.calls % len(answers)]
        self.calls += 1
        return text
