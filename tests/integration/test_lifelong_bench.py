"""The `smoke` lifelong benchmark end to end: real simulator, real MiniLM, worker processes, add_expert
on a pool on disk, the statistics and the report. The metric code is checked against the per-episode
records: FWT / NBT / AUC recomputed here from the rows by LIBERO's rule must equal the results'.

Asserts on the shape and consistency of results.json, never on speed or on how well methods do."""

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    import os

    from moira.benchmarks.lifelong import run_lifelong

    base = tmp_path_factory.mktemp("lifelong-smoke")
    cwd = os.getcwd()
    os.chdir(base)
    try:  # a relative --out, as users type it (pools inside the run hold these paths)
        run_lifelong("smoke", out="out", progress=False)
    finally:
        os.chdir(cwd)
    out = base / "out"
    return out, json.loads((out / "results.json").read_text())


def _rows(r):
    cols = r["episodes"]["columns"]
    return [dict(zip(cols, row, strict=True)) for row in r["episodes"]["rows"]]


def test_files_and_keys(results):
    out, r = results
    for name in ("results.json", "report.md", "success_matrix.png", "nbt_compute.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert r["git_revision"] and set(r["lifelong"]) == {"SeqL", "ER", "EWC", "MTL", "MoIRA", "MoIRA-oracle"}
    for m, s in r["lifelong"].items():
        for x in ("FWT", "NBT", "AUC"):
            assert s[x]["ci95"][0] <= s[x]["mean"] + 1e-12 and s[x]["mean"] <= s[x]["ci95"][1] + 1e-12, (m, x)
    assert len(r["final_stage"]["tests"]) == 4
    for t in r["final_stage"]["tests"]:
        assert 0 <= t["p_mcnemar"] <= t["p_holm"] <= 1
    assert "FWT" in (out / "report.md").read_text()


def test_metrics_recomputed_from_the_episode_rows(results):
    from moira.benchmarks.lifelong_metrics import from_checkpoints, libero_metrics

    _, r = results
    rows = _rows(r)
    E = r["config"]["profile"]["train"]["checkpoints"]
    for m in r["lifelong"]:
        vals = {x: [] for x in ("FWT", "NBT", "AUC")}
        for u in r["units"]:
            fams, K = u["families"], len(u["families"])
            full = np.full((K, K, E), np.nan)
            # success rate per (stage, family, checkpoint) from the rows
            acc = {}
            for row in rows:
                if row["seed"] == u["seed"] and row["order"] == u["order"] and (
                        row["method"] == m or (row["method"] == "shared" and not (m == "MoIRA" and row["stage"] == 0))):
                    acc.setdefault((row["stage"], fams.index(row["family"]), row["checkpoint"]), []).append(row["success"])
            for (s, k, e), v in acc.items():
                full[s, k, e] = np.mean(v)
            best = u["best"][m]
            curves, after, _ = from_checkpoints(full, best=best)
            lm = libero_metrics(curves, after, best=best)
            for x in vals:
                vals[x].append(lm[x])
            if m not in ("MoIRA", "MoIRA-oracle"):
                assert best == [int(np.argmax(c)) for c in curves]  # LIBERO's first best checkpoint
        for x in vals:
            assert np.mean(vals[x]) == pytest.approx(r["lifelong"][m][x]["mean"], abs=1e-9), (m, x)


def test_moira_grew_its_pool_one_expert_per_stage_and_routed_over_it(results):
    _, r = results
    for u in r["units"]:
        stages = sorted({x["stage"] for x in u["routing"]})
        assert stages == list(range(len(u["families"])))
        for s in stages:
            experts = {x["expert"] for x in u["routing"] if x["stage"] == s}
            assert experts == {f"ll_{f}" for f in u["families"][: s + 1]}
        assert len(u["add_expert_s"]) == len(u["families"])
    rows = _rows(r)
    oracle = [x for x in rows if x["method"] == "MoIRA-oracle" and x["stage"] > 0]
    assert oracle and all(x["expert"].startswith("ll_") or ".k" in x["expert"] for x in oracle)


def test_every_method_ran_the_same_final_stage_episodes(results):
    _, r = results
    n = {t["baseline"]: t["n"] for t in r["final_stage"]["tests"]}
    want = sum(len(u["families"]) for u in r["units"]) * r["config"]["profile"]["tasks_per_family"] * \
        r["config"]["profile"]["episodes"]
    assert set(n.values()) == {want}


def test_success_matrices_per_method_order_and_seed_are_the_rows_read_by_libero_rule(results):
    _, r = results
    rows = _rows(r)
    for m, mats in r["success_matrices"].items():
        assert {(x["seed"], x["order"]) for x in mats} == {(u["seed"], u["order"]) for u in r["units"]}
        for x in mats:
            K = len(x["families"])
            for i in range(K):
                for j in range(K):
                    if j > i:
                        assert x["c"][i][j] is None
                        continue
                    # c(i, j): family j's rows at stage i's best checkpoint (stage 1 of a shared method: "shared")
                    got = [row["success"] for row in rows if row["seed"] == x["seed"] and row["order"] == x["order"]
                           and row["stage"] == i and row["checkpoint"] == x["best"][i]
                           and row["family"] == x["families"][j]
                           and (row["method"] == m or (row["method"] == "shared" and i == 0 and m != "MoIRA"))]
                    assert got and x["c"][i][j] == pytest.approx(np.mean(got), abs=1e-12), (m, x["order"], i, j)


def test_paired_counts_and_routing_forgetting_recomputed_from_the_records(results):
    _, r = results
    rows = _rows(r)

    def final(m):
        out = {}
        for u in r["units"]:
            K = len(u["families"])
            b = u["best"][m][K - 1]
            for row in rows:
                if row["seed"] == u["seed"] and row["order"] == u["order"] and row["method"] == m \
                        and row["stage"] == K - 1 and row["checkpoint"] == b:
                    out[(row["seed"], row["order"], row["task"], row["episode"])] = row["success"]
        return out

    moira = final("MoIRA")
    for t in r["final_stage"]["tests"]:
        other = final(t["baseline"])
        assert set(other) == set(moira)
        assert t["only_moira"] == sum(moira[k] and not other[k] for k in moira)
        assert t["only_baseline"] == sum(other[k] and not moira[k] for k in moira)
    lost = n = 0
    for u in r["units"]:
        K = len(u["families"])
        for x in u["routing"]:
            k = u["families"].index(x["family"])
            if k < K - 1 and x["stage"] == k:
                fin = [y for y in u["routing"] if y["stage"] == K - 1 and y["instruction"] == x["instruction"]
                       and y["task"] == x["task"]]
                assert len(fin) == 1
                n += 1
                lost += x["correct"] and not fin[0]["correct"]
    f = r["routing_summary"]["forgetting"]
    assert (f["lost"], f["n"]) == (lost, n) and n > 0
    assert set(r["acceptance"]) >= {"NBT<=0.02", "AUC>=ER", "AUC within 0.05 of MTL", "compute<=1/2 MTL",
                                    "routing forgetting<=2%", "wall<=60 min"}
