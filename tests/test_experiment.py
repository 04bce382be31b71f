"""`asvnav experiment` end to end on a small subset: results.json, figures, docs/results.md.

asvnav's own adaptive IQN runs from the shipped models (models/), the reference methods from
the reference checkpoints in tests/data/reference_pretrained (both committed); a method whose
model is missing is checked on its own, small run.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from asvnav.cli import main
from asvnav.errors import UserError
from asvnav.experiments import figures as F
from asvnav.experiments.protocol import (
    ExperimentConfig,
    choose_fig6_episode,
    run_experiment,
    select_scenarios,
)
from asvnav.experiments.report import FAILS, HOLDS, NOT_EVALUATED, targets
from asvnav.policies.evaluate import summarize

PER_LEVEL = 2
_HERE = Path(__file__).resolve().parent
REFERENCE = _HERE / "data" / "reference_pretrained"
MODELS = _HERE.parent / "models"  # the shipped models: asvnav's own adaptive IQN runs


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One small experiment through the CLI: (results, out dir, docs path)."""
    tmp = tmp_path_factory.mktemp("experiment")
    out, docs = tmp / "results", tmp / "docs" / "results.md"
    assert (MODELS / "iqn.onnx").is_file() and (REFERENCE / "IQN").is_dir()
    argv = ["experiment", "--episodes-per-level", str(PER_LEVEL),
            "--methods", "adaptive-iqn,apf,rvo", "--models", str(MODELS),
            "--out", str(out), "--docs", str(docs), "--workers", "2",
            "--compare-reference", str(REFERENCE)]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    return results, out, docs


def _strip(records):
    out = copy.deepcopy(records)
    for rec in out:
        for v in rec["vessels"]:
            v.pop("trajectory", None)
    return out


def test_results_structure(run):
    results, _, _ = run
    assert set(results["sets"]) == {"obstacles", "no-obstacles"}
    expected = {"adaptive-iqn", "apf", "rvo", "ref-adaptive-iqn", "ref-iqn", "ref-dqn"}
    assert {m["name"] for m in results["methods"]} == expected
    assert results["skipped"] == {}
    for set_name, s in results["sets"].items():
        assert set(s["methods"]) == expected
        for res in s["methods"].values():
            eps = res["episodes"]
            assert len(eps) == 5 * PER_LEVEL
            assert [e["level"] for e in eps] == [lv for lv in range(5) for _ in range(PER_LEVEL)]
            assert [e["n_vessels"] for e in eps] == [3 + e["level"] for e in eps]
            with_traj = [i for i, e in enumerate(eps)
                         if any("trajectory" in v for v in e["vessels"])]
            if set_name == "obstacles":
                assert with_traj == [results["fig6"]["position"]]
            else:
                assert with_traj == []


def test_missing_model_is_skipped_with_its_reason(tmp_path):
    """An empty models folder: adaptive IQN is skipped with the reason, never silently, in
    results.json and in the report (one set, one episode per level, APF only besides)."""
    models, out, docs = tmp_path / "no-models", tmp_path / "out", tmp_path / "docs" / "r.md"
    models.mkdir()
    assert main(["experiment", "--set", "no-obstacles", "--episodes-per-level", "1",
                 "--methods", "adaptive-iqn,apf", "--models", str(models), "--out", str(out),
                 "--docs", str(docs), "--workers", "1"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert "model missing" in results["skipped"]["adaptive-iqn"]
    assert set(results["sets"]["no-obstacles"]["methods"]) == {"apf"}
    text = docs.read_text()
    assert "not evaluated" in text and "model missing" in text


def test_episodes_are_the_first_of_each_level(run):
    results, _, _ = run
    scenarios, file_index = select_scenarios("paper:obstacles", PER_LEVEL)
    eps = results["sets"]["obstacles"]["methods"]["apf"]["episodes"]
    assert [e["scenario"] for e in eps] == [s.name for s in scenarios]
    assert [e["file_index"] for e in eps] == file_index
    # first N of each level of the set file
    from asvnav.sim.files import load_scenarios

    full = load_scenarios("paper:obstacles")
    for level in range(5):
        first = [i for i, s in enumerate(full) if s.level == level][:PER_LEVEL]
        assert [e["file_index"] for e in eps if e["level"] == level] == first


def test_summaries_recompute_from_episodes(run):
    results, _, _ = run
    for s in results["sets"].values():
        for res in s["methods"].values():
            eps = res["episodes"]
            assert summarize(_strip(eps)) == res["summary"]
            for level in range(5):
                lv = [e for e in eps if e["level"] == level]
                rate = sum(all(v["outcome"] == "goal" for v in e["vessels"]) for e in lv) / len(lv)
                assert res["summary"][str(level)]["success_rate"] == rate


def _png_pixels(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as img:
        assert img.format == "PNG"
        return np.asarray(img.convert("RGB"), dtype=np.float64)


def test_every_figure_is_a_real_image(run):
    results, out, docs = run
    drawn = {"fig4", "fig5", "fig6"}
    assert {k for k, v in results["figures"].items() if "file" in v} == drawn
    assert "skipped" in results["figures"]["fig3"]  # no --runs
    for name in drawn:
        for path in (out / "figures" / F.FIGURE_FILES[name],
                     docs.parent / "figures" / F.FIGURE_FILES[name]):
            px = _png_pixels(path)
            assert px.shape[0] >= 400 and px.shape[1] >= 600, (name, px.shape)
            assert px.std() > 20, f"{name} looks blank"
            # many distinct colours: a drawing, not a flat fill
            assert len(np.unique(px.reshape(-1, 3), axis=0)) > 20


def test_fig4_draws_the_numbers_of_results_json(run, tmp_path):
    results, _, _ = run
    drawn = F.fig4(results, tmp_path / "fig4.png")
    for set_name, s in results["sets"].items():
        for m, res in s["methods"].items():
            summary = res["summary"]
            assert drawn["success_rate"][set_name][m] == [
                summary[str(lv)]["success_rate"] for lv in range(5)]
            for metric in ("time", "energy"):
                got = drawn[f"{metric}_median"][set_name][m]
                want = [summary[str(lv)][metric]["median"] for lv in range(5)]
                for g, w in zip(got, want, strict=True):
                    if w is None:
                        assert math.isnan(g)
                    else:
                        assert g == pytest.approx(w, rel=1e-12)


def test_fig6_episode_follows_the_rule(run, tmp_path):
    results, _, _ = run
    f6 = results["fig6"]
    assert (f6["set"], f6["level"], f6["n_vessels"], f6["n_cores"], f6["n_obstacles"]) == \
        ("obstacles", 4, 7, 8, 8)
    per_method = results["sets"]["obstacles"]["methods"]
    primary = f6["primary"]
    assert primary == "adaptive-iqn"  # asvnav's own model, when it was evaluated
    pos = f6["position"]

    def lost(i):
        return sum(v["outcome"] != "goal" for m, r in per_method.items() if m != primary
                   for v in r["episodes"][i]["vessels"])

    level4 = [i for i, e in enumerate(per_method[primary]["episodes"]) if e["level"] == 4]
    solved = [i for i in level4 if per_method[primary]["episodes"][i]["success"]]
    pool = solved or level4
    assert pos in pool
    assert all(lost(i) < lost(pos) or (lost(i) == lost(pos) and i >= pos) for i in pool)
    assert f6["failed_vessels_other_methods"] == lost(pos)
    assert choose_fig6_episode(results["sets"]["obstacles"])["position"] == pos
    # trajectories start at the scenario's starts; reached vessels end near their goals
    sc = F.fig6_scenario(results)
    assert sc.name == f6["scenario"]
    for res in per_method.values():
        vessels = res["episodes"][pos]["vessels"]
        for r, v in enumerate(vessels):
            traj = np.asarray(v["trajectory"])
            assert traj.shape == (v["steps"] + 1, 2)
            assert np.allclose(traj[0], sc.start[r], atol=1e-3)
            if v["outcome"] == "goal":
                assert np.hypot(*(traj[-1] - sc.goal[r])) <= 2.0 + 1e-3
    drawn = F.fig6(results, tmp_path / "fig6.png")
    assert drawn == {m: [v["outcome"] for v in r["episodes"][pos]["vessels"]]
                     for m, r in per_method.items()}


def test_fig5_distributions(run, tmp_path):
    results, _, _ = run
    f5 = results["fig5"]
    assert f5["logged_run"] == "adaptive-iqn" and len(f5["instants"]) == 2
    for inst in f5["instants"]:
        adaptive, greedy = inst["distributions"]
        assert (adaptive["risk"], greedy["risk"]) == ("adaptive", "greedy")
        assert greedy["cvar"] == 1.0
        assert adaptive["cvar"] == pytest.approx(inst["phi"], abs=1e-6)
        for d in inst["distributions"]:
            z = np.asarray(d["quantiles"])
            assert z.shape == (f5["k"], 9)
            assert np.allclose(z.mean(axis=0), d["q"], atol=1e-4)
            assert d["action"] == int(np.argmax(d["q"]))
            assert np.allclose(d["taus"], (np.arange(f5["k"]) + 0.5) / f5["k"])
    first, second = f5["instants"]
    assert first["phi"] > 0 and (first["phi"] <= second["phi"] or second["phi"] == 0)
    if "differ" in second["why"]:
        assert second["distributions"][0]["action"] != second["distributions"][1]["action"]
    drawn = F.fig5(results, tmp_path / "fig5.png")
    for i, inst in enumerate(f5["instants"]):
        for j, d in enumerate(inst["distributions"]):
            assert drawn["chosen"][i][j] == d["action"]
            assert np.allclose(drawn["means"][i][j], d["q"], atol=1e-4)


def test_report(run):
    results, _, docs = run
    text = docs.read_text()
    assert results["command"] in text and "--docs" in results["command"]
    assert "## Targets" in text
    assert "(a) asvnav adaptive IQN >= reference adaptive IQN" in text
    assert "model missing" not in text
    for set_name in ("paper:obstacles", "paper:no-obstacles"):
        assert f"## Set `{set_name}`" in text
    apf = results["sets"]["obstacles"]["methods"]["apf"]["summary"]["4"]
    assert f"| APF | {100 * apf['success_rate']:.1f}% | {apf['episodes']} |" in text
    for status in results["figures"].values():
        if "file" in status:
            assert f"(figures/{status['file']})" in text
            assert (docs.parent / "figures" / status["file"]).is_file()


def test_report_only_regenerates_the_same_report(run):
    results, out, docs = run
    before = docs.read_text()
    docs.write_text("stale")
    assert main(["experiment", "--report-only", "--out", str(out), "--docs", str(docs)]) == 0
    assert docs.read_text() == before


def _fake(rates: dict[str, list[float]]) -> dict:
    """A results dict with only the success rates that targets() reads."""
    methods = {m: {"summary": {str(lv): {"success_rate": r} for lv, r in enumerate(rs)}}
               for m, rs in rates.items()}
    return {"sets": {"obstacles": {"methods": methods},
                     "no-obstacles": {"methods": copy.deepcopy(methods)}},
            "skipped": {}}


def test_targets_can_hold_and_fail():
    good = {"adaptive-iqn": [1.0, 0.9, 0.9, 0.8, 0.7],
            "ref-adaptive-iqn": [1.0, 0.9, 0.8, 0.7, 0.6],
            "iqn": [1.0, 0.9, 0.8, 0.7, 0.6], "ref-iqn": [1.0] * 5,
            "dqn": [0.9, 0.8, 0.7, 0.5, 0.4], "ref-dqn": [0.5] * 5,
            "apf": [0.7, 0.5, 0.3, 0.1, 0.1], "rvo": [0.6, 0.4, 0.2, 0.1, 0.0]}
    t = targets(_fake(good))
    assert t["a"]["verdict"] == HOLDS and t["b"]["verdict"] == HOLDS
    assert t["b-ref"]["verdict"] == FAILS  # ref adaptive 0.7 < ref greedy 1.0 at level 3
    worse = copy.deepcopy(good)
    worse["adaptive-iqn"][1] = 0.85  # below the reference on one level
    assert targets(_fake(worse))["a"]["verdict"] == FAILS
    tie = copy.deepcopy(good)
    tie["dqn"][4] = tie["iqn"][4]  # greedy IQN must be strictly better than DQN
    t = targets(_fake(tie))
    assert t["a"]["verdict"] == HOLDS and t["b"]["verdict"] == FAILS
    missing = {k: v for k, v in good.items() if k != "adaptive-iqn"}
    res = _fake(missing)
    res["skipped"] = {"adaptive-iqn": "model missing: models/iqn.onnx not found"}
    t = targets(res)
    assert t["a"]["verdict"] == NOT_EVALUATED
    assert any("model missing" in text for _, text in t["a"]["checks"])
    assert t["b"]["verdict"] == NOT_EVALUATED  # adaptive >= greedy cannot be checked
    del res["sets"]["no-obstacles"]
    assert any("no-obstacles set was not run" in text for _, text in targets(res)["b"]["checks"])


def test_same_seed_same_numbers(tmp_path):
    def once(workers: int, seed: int) -> dict:
        cfg = ExperimentConfig(sets=("no-obstacles",), episodes_per_level=1, methods=("rvo",),
                               models_dir=tmp_path, seed=seed, workers=workers,
                               out=tmp_path / "out", progress=False)
        res = run_experiment(cfg, note=lambda msg: None)
        return res["sets"]["no-obstacles"]["methods"]["rvo"]

    a, b = once(1, 3), once(2, 3)
    assert a["summary"] == b["summary"] and a["episodes"] == b["episodes"]


def test_bad_arguments(tmp_path, capsys):
    base = ["experiment", "--out", str(tmp_path), "--episodes-per-level", "1"]
    assert main([*base, "--methods", "apf,sailing"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert main([*base, "--methods", "ref-iqn"]) == 2
    assert "--compare-reference" in capsys.readouterr().err
    with pytest.raises(UserError, match="episodes-per-level"):
        run_experiment(ExperimentConfig(episodes_per_level=0, out=tmp_path), note=print)


def test_fig3_skips_with_a_reason(tmp_path):
    with pytest.raises(F.FigureSkipped, match="no training runs"):
        F.fig3([], tmp_path / "fig3.png")
    with pytest.raises(F.FigureSkipped, match="not found"):
        F.fig3([tmp_path / "nope"], tmp_path / "fig3.png")
    assert not (tmp_path / "fig3.png").exists()


def test_fig3_draws_learning_curves_of_runs(tmp_path):
    runs = []
    for algo, seed in (("iqn", 0), ("iqn", 1), ("dqn", 0)):
        d = tmp_path / f"{algo}-{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"algo": algo, "seed": seed}))
        rng = np.random.default_rng(seed)
        lines = [json.dumps({"step": 1000 * k, "eval/success_rate": min(1.0, 0.1 * k),
                             "eval/mean_return": float(rng.normal(10 * k, 5))})
                 for k in range(1, 11)]
        (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        runs.append(d)
    F.fig3(runs, tmp_path / "fig3.png")
    px = _png_pixels(tmp_path / "fig3.png")
    assert px.std() > 20


def test_sign_test_p_values():
    from asvnav.experiments.report import sign_test_p

    assert sign_test_p(0, 0) == 1.0 and sign_test_p(3, 3) == 1.0
    assert sign_test_p(0, 6) == pytest.approx(2 / 64)
    assert sign_test_p(8, 2) == pytest.approx(2 * (1 + 10 + 45) / 1024)
    assert sign_test_p(2, 8) == sign_test_p(8, 2)


def test_paired_comparison_counts_episodes_one_by_one(run):
    from asvnav.experiments.report import paired, render

    results, _, _ = run
    res = copy.deepcopy(results)
    for s in res["sets"].values():  # stand-ins: apf as ours, rvo as the reference
        s["methods"]["adaptive-iqn"] = s["methods"]["apf"]
        s["methods"]["ref-adaptive-iqn"] = s["methods"]["rvo"]
    cmp = paired(res, "obstacles", "adaptive-iqn", "ref-adaptive-iqn")
    ours = res["sets"]["obstacles"]["methods"]["apf"]["episodes"]
    theirs = res["sets"]["obstacles"]["methods"]["rvo"]["episodes"]
    for level, row in cmp.items():
        pairs = [(a["success"], b["success"]) for a, b in zip(ours, theirs, strict=True)
                 if str(a["level"]) == level]
        assert row["n"] == len(pairs) == PER_LEVEL
        assert row["only_left"] == sum(a and not b for a, b in pairs)
        assert row["only_right"] == sum(b and not a for a, b in pairs)
        assert row["both"] + row["only_left"] + row["only_right"] + row["neither"] == row["n"]
    text = render(res, {}, "asvnav experiment ...")
    assert "| obstacles | 0 | 2 |" in text and "McNemar" in text
    # the real pair (asvnav's adaptive IQN and the reference's) is compared too
    real = paired(results, "obstacles", "adaptive-iqn", "ref-adaptive-iqn")
    assert real is not None and all(row["n"] == PER_LEVEL for row in real.values())
    without = copy.deepcopy(results)
    for s in without["sets"].values():
        del s["methods"]["adaptive-iqn"]
    assert paired(without, "obstacles", "adaptive-iqn", "ref-adaptive-iqn") is None
    assert "McNemar" not in render(without, {}, "asvnav experiment ...")
