"""Do the ONNX and the sentence-transformers MiniLM route the built-in pools alike?

Every built-in pool's default router (the LIBERO cascades with their SmolLM2 stage, for the
instructions that reach it) on its catalogue task set, originals and rephrasings, once per encoder,
each in its own process and cache folder (the description-embedding cache is keyed by the model's
name, which both paths share):

    MOIRA_CACHE_DIR=/tmp/a python scripts/compare_encoders.py st > st.json
    MOIRA_CACHE_DIR=/tmp/b python scripts/compare_encoders.py onnx > onnx.json
    python scripts/compare_encoders.py compare st.json onnx.json
"""

import json
import sys


def decisions(which: str) -> dict:
    from moira.encoders import default_encoder, routing_encoder
    from moira.experts import builtin_pool_names, load_pool
    from moira.routers import make_router
    from moira.tasks import default_task_set, load_task_set

    enc = default_encoder() if which == "st" else routing_encoder()
    print(type(enc).__name__, file=sys.stderr)
    out = {}
    for name in builtin_pool_names():
        pool = load_pool(name)
        r = make_router(None, pool, encoder=enc)
        texts = sorted({it.instruction for pert in (False, True)
                        for it in load_task_set(default_task_set(pool), pool, perturbed=pert)})
        out[name] = [{"instruction": d.instruction, "expert": d.expert_id, "abstained": d.abstained,
                      "flags": list(d.flags), "top_score": d.top_score} for d in r.route_batch(texts)]
        print(name, len(texts), file=sys.stderr)
    return out


def compare(a_path: str, b_path: str) -> None:
    a, b = json.load(open(a_path)), json.load(open(b_path))
    rows = differ = 0
    worst = 0.0
    for pool in a:
        lm = 0
        for x, y in zip(a[pool], b[pool], strict=True):
            assert x["instruction"] == y["instruction"]
            rows += 1
            if (x["expert"], x["abstained"], x["flags"]) != (y["expert"], y["abstained"], y["flags"]):
                differ += 1
                print("differs:", pool, x, y)
            worst = max(worst, abs(x["top_score"] - y["top_score"]))
            lm += any(f == "novel" for f in x["flags"]) and pool.startswith("libero")
        print(f"{pool}: {len(a[pool])} instructions, {lm} reached the LM")
    print(f"{rows} decisions, {differ} differ; largest best-score difference {worst:.2e}")


if __name__ == "__main__":
    if sys.argv[1] == "compare":
        compare(sys.argv[2], sys.argv[3])
    else:
        json.dump(decisions(sys.argv[1]), sys.stdout)
