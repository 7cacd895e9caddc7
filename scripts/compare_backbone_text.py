"""What switching the Meta-World backbone's text conditioning to the ONNX MiniLM would change.

The largest |action difference| of the shipped backbone with each of its adapters (multi-LoRA regime)
when the instruction embedding comes from the ONNX export instead of sentence-transformers (what the
adapters were trained on), over every catalogue instruction (originals and rephrasings), each with
a random state:  python scripts/compare_backbone_text.py
"""
import numpy as np, torch
from moira.encoders import SentenceTransformerEncoder
from moira.onnx_encoder import OnnxEncoder
from moira.experts import load_pool
from moira.engine import backend_for_pool
from moira.tasks import load_task_set
pool = load_pool("metaworld")
texts = sorted({i.instruction for p in (False, True) for i in load_task_set("metaworld", pool, perturbed=p)})
worst = 0.0
rng = np.random.default_rng(0)
states = rng.normal(size=(len(texts), 39)).astype(np.float32)
outs = {}
for name, enc in (("st", SentenceTransformerEncoder()), ("onnx", OnnxEncoder())):
    be = backend_for_pool(pool, regime="multi-lora", encoder=enc)
    obs = [{"observation/state": s, "prompt": t} for s, t in zip(states, texts)]
    outs[name] = {e: np.asarray(be.infer_batch(obs, [e] * len(obs))) for e in pool.ids}
for e in pool.ids:
    d = float(np.max(np.abs(outs["st"][e] - outs["onnx"][e])))
    worst = max(worst, d)
    print(e, f"{d:.2e}")
print("texts", len(texts), "max |action difference|", f"{worst:.2e}")
