"""`asvnav experiment` end to end on a small subset: results.json, figures, docs/results.md.

asvnav's own adaptive IQN runs from the shipped models (models/), the reference methods from
the reference checkpoints in tests/data/reference_pretrained (both committed); a method whose
model is missing is checked on its own, small run.
"""

from __future__ import annotations

import copy
import json
import math
import os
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
def run_and_drawn(tmp_path_factory):
    """One small experiment through the CLI: (results, out dir, docs path, drawn), drawn
    holding what the CLI's fig4, fig5 and fig6 returned (what they drew) as it drew them."""
    tmp = tmp_path_factory.mktemp("experiment")
    out, docs = tmp / "results", tmp / "docs" / "results.md"
    assert (MODELS / "iqn.onnx").is_file() and (REFERENCE / "IQN").is_dir()
    argv = ["experiment", "--episodes-per-level", str(PER_LEVEL),
            "--methods", "adaptive-iqn,apf,rvo", "--models", str(MODELS),
            "--out", str(out), "--docs", str(docs), "--workers", "2",
            "--compare-reference", str(REFERENCE)]
    drawn: dict[str, object] = {}

    def keep(name, real):
        def draw(*args, **kw):
            drawn[name] = real(*args, **kw)
            return drawn[name]
        return draw

    with pytest.MonkeyPatch.context() as mp:
        for name in ("fig4", "fig5", "fig6"):
            mp.setattr(F, name, keep(name, getattr(F, name)))
        assert main(argv) == 0
    assert sorted(drawn) == ["fig4", "fig5", "fig6"]
    results = json.loads((out / "results.json").read_text())
    return results, out, docs, drawn


@pytest.fixture(scope="module")
def run(run_and_drawn):
    """(results, out dir, docs path) of the small experiment."""
    return run_and_drawn[:3]


@pytest.fixture(scope="module")
def drawn(run_and_drawn):
    """{fig4|fig5|fig6: what the experiment's own drawing of that figure returned}."""
    return run_and_drawn[3]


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
            # many distinct colours: a drawing, not a flat fill (colours counted as 24-bit
            # codes: np.unique over rows of 3 sorts far slower)
            rgb = px.astype(np.uint32)
            assert len(np.unique((rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2])) > 20


def test_fig4_draws_the_numbers_of_results_json(run, drawn):
    results, _, _ = run
    drawn = drawn["fig4"]  # as the experiment drew figures/fig4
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


def test_fig6_episode_follows_the_rule(run, drawn):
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
    # what the experiment's fig6 drew: each method's outcomes on that episode
    assert drawn["fig6"] == {m: [v["outcome"] for v in r["episodes"][pos]["vessels"]]
                             for m, r in per_method.items()}


def test_fig5_distributions(run, drawn):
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
    drawn = drawn["fig5"]  # as the experiment drew figures/fig5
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
        assert row["pairs"] == len(pairs) == PER_LEVEL
        assert row["only_left"] == sum(a and not b for a, b in pairs)
        assert row["only_right"] == sum(b and not a for a, b in pairs)
        assert row["both"] + row["only_left"] + row["only_right"] + row["neither"] == \
            row["pairs"]
    text = render(res, {}, "asvnav experiment ...")
    assert "| obstacles | 0 | 2 |" in text and "McNemar" in text
    # the real pair (asvnav's adaptive IQN and the reference's) is compared too
    real = paired(results, "obstacles", "adaptive-iqn", "ref-adaptive-iqn")
    assert real is not None and all(row["pairs"] == PER_LEVEL for row in real.values())
    without = copy.deepcopy(results)
    for s in without["sets"].values():
        del s["methods"]["adaptive-iqn"]
    assert paired(without, "obstacles", "adaptive-iqn", "ref-adaptive-iqn") is None
    assert "McNemar" not in render(without, {}, "asvnav experiment ...")


# ------------------------------------------------------------------ over seeds

SEEDS = [0, 1, 2]
_V2_KEYS = ("stochastic", "seeds", "per_seed", "over_seeds", "seed_episodes", "note")


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    """A small experiment over seeds 0 1 2 (obstacle set, adaptive IQN and APF) through the
    CLI, counting the evaluations per method and seed (all of them in one batch of work
    units): (results, out, docs, calls)."""
    from asvnav.experiments import protocol

    tmp = tmp_path_factory.mktemp("seeded")
    out, docs = tmp / "results", tmp / "docs" / "results.md"
    calls: list[tuple[str, int]] = []
    batches: list[int] = []
    real = protocol.evaluate_runs

    def counting(runs, **kw):
        batches.append(len(runs))
        calls.extend((run.spec.name, run.seed) for run in runs)
        return real(runs, **kw)

    argv = ["experiment", "--set", "obstacles", "--episodes-per-level", str(PER_LEVEL),
            "--methods", "adaptive-iqn,apf", "--models", str(MODELS),
            "--seeds", *map(str, SEEDS), "--out", str(out), "--docs", str(docs),
            "--workers", "2", "--no-progress"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(protocol, "evaluate_runs", counting)
        assert main(argv) == 0
    assert batches == [len(SEEDS) + 1]
    results = json.loads((out / "results.json").read_text())
    return results, out, docs, calls


def _runs_of(res):
    """Episode records per seed of one method's results, trajectories stripped."""
    runs = {int(k): v for k, v in res["seed_episodes"].items()}
    runs[res["seeds"][0]] = res["episodes"]
    return {k: _strip(v) for k, v in sorted(runs.items())}


def test_stochastic_methods_run_per_seed_deterministic_once(seeded):
    from asvnav.policies.evaluate import summarize_seeds

    results, _, _, calls = seeded
    assert results["format_version"] == 2 and results["seeds"] == SEEDS
    assert results["seed"] == SEEDS[0]
    assert "--seeds 0 1 2" in results["command"]
    assert sorted(calls) == [("adaptive-iqn", s) for s in SEEDS] + [("apf", 0)]
    info = {m["name"]: m for m in results["methods"]}
    assert info["adaptive-iqn"]["stochastic"] is True and info["apf"]["stochastic"] is False
    per_method = results["sets"]["obstacles"]["methods"]
    iqn, apf = per_method["adaptive-iqn"], per_method["apf"]
    assert iqn["stochastic"] and iqn["seeds"] == SEEDS and set(iqn["seed_episodes"]) == {"1", "2"}
    assert not apf["stochastic"] and apf["seeds"] == [0] and apf["seed_episodes"] == {}
    assert "deterministic" in apf["note"] and "stands for every seed" in apf["note"]
    for res in (iqn, apf):
        runs = _runs_of(res)
        assert list(res["per_seed"]) == [str(s) for s in runs]
        for seed, recs in runs.items():
            assert res["per_seed"][str(seed)] == summarize(recs)
            assert [e["level"] for e in recs] == [lv for lv in range(5) for _ in range(PER_LEVEL)]
        assert res["summary"] == res["per_seed"]["0"]
        assert res["over_seeds"] == summarize_seeds([summarize(r) for r in runs.values()])
    assert iqn["over_seeds"]["all"]["seeds"] == 3 and apf["over_seeds"]["all"]["seeds"] == 1


def test_iqn_seeds_differ_and_the_same_seed_repeats(seeded, run):
    results, _, _, _ = seeded
    runs = _runs_of(results["sets"]["obstacles"]["methods"]["adaptive-iqn"])

    def trace(recs):
        return [[(v["outcome"], v["steps"], v["energy"]) for v in e["vessels"]] for e in recs]

    assert trace(runs[0]) != trace(runs[1]) and trace(runs[1]) != trace(runs[2])
    # seed 0 here is the single-seed run's seed 0 (another experiment, other methods)
    single = run[0]["sets"]["obstacles"]["methods"]["adaptive-iqn"]["episodes"]
    assert _strip(runs[0]) == _strip(single)


def test_apf_does_not_depend_on_the_seed(tmp_path):
    """What lets one APF run stand for every seed: another seed gives the same records."""
    def once(seed: int) -> dict:
        cfg = ExperimentConfig(sets=("no-obstacles",), episodes_per_level=1, methods=("apf",),
                               models_dir=tmp_path, seed=seed, workers=1,
                               out=tmp_path / "out", progress=False)
        return run_experiment(cfg, note=lambda msg: None)["sets"]["no-obstacles"]["methods"]

    a, b = once(0), once(7)
    assert a["apf"]["episodes"] == b["apf"]["episodes"] and a["apf"]["stochastic"] is False


def test_report_over_seeds(seeded):
    from asvnav.experiments.report import basis, compare

    results, out, docs, _ = seeded
    text = docs.read_text()
    assert "Judged on the mean success rate over seeds 0 1 2" in text
    assert "that run stands for every seed" in text
    over = results["sets"]["obstacles"]["methods"]["adaptive-iqn"]["over_seeds"]["4"]
    row = (f"| Adaptive IQN | 3 seeds | {100 * over['success_mean']:.1f}% ± "
           f"{100 * over['success_std']:.1f} [{100 * over['success_min']:.0f}, "
           f"{100 * over['success_max']:.0f}] | {PER_LEVEL} | "
           f"{over['collisions_obstacle_mean']:.1f} | {over['collisions_vessel_mean']:.1f} | "
           f"{over['timeouts_mean']:.1f} |")
    assert row in text
    apf = results["sets"]["obstacles"]["methods"]["apf"]["summary"]["4"]
    assert f"| APF | 1 (deterministic) | {100 * apf['success_rate']:.1f}% (one run) |" in text
    # targets compare the means; with two seeds, the first seed alone
    status, check = compare(results, "obstacles", "4", "adaptive-iqn", "apf", strict=False)
    assert f"{100 * over['success_mean']:.1f}% vs {100 * apf['success_rate']:.1f}%" in check
    assert status == (HOLDS if over["success_mean"] >= apf["success_rate"] else FAILS)
    two = dict(results, seeds=[0, 1])
    assert "seed 0 alone" in basis(two)
    first = results["sets"]["obstacles"]["methods"]["adaptive-iqn"]["summary"]["4"]
    _, check = compare(two, "obstacles", "4", "adaptive-iqn", "apf", strict=False)
    assert f"{_pct0(first['success_rate'])} vs {_pct0(apf['success_rate'])}" in check
    # --report-only rewrites the same report from results.json
    before = docs.read_text()
    docs.write_text("stale")
    assert main(["experiment", "--report-only", "--out", str(out), "--docs", str(docs)]) == 0
    assert docs.read_text() == before


def _pct0(x: float) -> str:
    return f"{100 * x:.0f}%"


def test_paired_test_pairs_every_seed(seeded):
    from asvnav.experiments.report import paired, render

    results, _, _, _ = seeded
    res = copy.deepcopy(results)
    methods = res["sets"]["obstacles"]["methods"]
    methods["ref-adaptive-iqn"] = methods["apf"]  # stand-in: deterministic, one run
    cmp = paired(res, "obstacles", "adaptive-iqn", "ref-adaptive-iqn")
    ours = _runs_of(methods["adaptive-iqn"])
    theirs = methods["apf"]["episodes"]
    for level, row in cmp.items():
        pairs = [(a["success"], b["success"]) for s in SEEDS
                 for a, b in zip(ours[s], theirs, strict=True) if str(a["level"]) == level]
        assert row["pairs"] == len(pairs) == len(SEEDS) * PER_LEVEL
        assert row["only_left"] == sum(a and not b for a, b in pairs)
        assert row["only_right"] == sum(b and not a for a, b in pairs)
    text = render(res, {}, "asvnav experiment ...")
    assert f"| obstacles | 0 | {len(SEEDS) * PER_LEVEL} |" in text
    assert "3 pairs per scenario" in text
    # a stochastic method whose other seeds' records are missing cannot be paired
    del methods["adaptive-iqn"]["seed_episodes"]["2"]
    with pytest.raises(ValueError, match="seed"):
        paired(res, "obstacles", "adaptive-iqn", "ref-adaptive-iqn")


def _as_format_1(results: dict) -> dict:
    """A results dict as the format-1 writer (one seed, no seed keys) wrote it."""
    old = copy.deepcopy(results)
    old["format_version"] = 1
    for key in ("seeds", "seeds_rule"):
        old.pop(key)
    for info in old["methods"]:
        info.pop("stochastic")
    for s in old["sets"].values():
        for res in s["methods"].values():
            for key in _V2_KEYS:
                res.pop(key, None)
    return old


def test_report_only_reads_format_1_and_keeps_the_safety_block(run, tmp_path):
    from asvnav.experiments.report import render

    results, out, _ = run
    assert results["seeds"] == [0] and "--seed 0" in results["command"]
    old = _as_format_1(results)
    old_out = tmp_path / "old"
    (old_out / "figures").mkdir(parents=True)
    (old_out / "results.json").write_text(json.dumps(old))
    docs = tmp_path / "docs" / "results.md"
    docs.parent.mkdir()
    block = "<!-- safety:begin -->\n\n## Safe navigation\n\nkept\n<!-- safety:end -->"
    docs.write_text("stale report\n\n" + block + "\n")
    assert main(["experiment", "--report-only", "--out", str(old_out), "--docs",
                 str(docs)]) == 0
    text = docs.read_text()
    assert "stale report" not in text and text.rstrip().endswith(block)
    assert text.count("safety:begin") == 1
    assert "Judged on the success rate with seed 0 alone" in text
    # the format-1 report is the single-seed report without the randomness column's words
    new = render(results, results["figures"], results["command"])
    for words in ("stochastic: one run per seed", "deterministic: one run for every seed"):
        new = new.replace(words, "-")
    assert render(old, results["figures"], results["command"]) == new
    for fig in ("fig4", "fig5", "fig6"):
        assert (old_out / "figures" / F.FIGURE_FILES[fig]).is_file()


def test_docs_written_through_a_symlink_keep_the_link(run, tmp_path):
    """A --docs target that is a symlink (a docs tree kept elsewhere): the file it points
    to is rewritten, and the link stays a link; figures are copied whole, with no
    temporary file left."""
    from asvnav.experiments.safety import BEGIN, END, write_block

    results, out, _ = run
    real = tmp_path / "elsewhere" / "results.md"
    real.parent.mkdir()
    real.write_text("stale report\n")
    docs = tmp_path / "docs" / "results.md"
    docs.parent.mkdir()
    docs.symlink_to(real)
    assert main(["experiment", "--report-only", "--out", str(out), "--docs", str(docs)]) == 0
    assert docs.is_symlink() and docs.resolve() == real
    assert "stale report" not in real.read_text() and "# Results" in real.read_text()
    write_block(docs, BEGIN + "safety" + END)
    assert docs.is_symlink() and real.read_text().endswith(BEGIN + "safety" + END + "\n")
    figures = sorted(p.name for p in (docs.parent / "figures").iterdir())
    assert figures == sorted(F.FIGURE_FILES[f] for f in ("fig4", "fig5", "fig6"))
    assert sorted(p.name for p in docs.parent.iterdir()) == ["figures", "results.md"]
    assert sorted(p.name for p in real.parent.iterdir()) == ["results.md"]


def test_bad_seeds_are_one_line_errors(tmp_path, capsys):
    from asvnav.experiments.protocol import check_seeds

    base = ["experiment", "--out", str(tmp_path / "o"), "--episodes-per-level", "1",
            "--methods", "apf", "--set", "no-obstacles"]
    for bad in (["--seeds", "1", "-1"], ["--seeds", "x"], ["--seed", "1", "--seeds", "2"],
                ["--seeds"]):
        with pytest.raises(SystemExit) as exc:
            main([*base, *bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert "Traceback" not in "\n".join(err) and "error:" in err[-1]
        assert "--seed" in err[-1]
    assert main([*base, "--seeds", "0", "1", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["asvnav: error: --seeds repeats a seed: 0 1 0"]
    assert not (tmp_path / "o" / "results.json").exists()
    for seeds in ((), (-1,), (1, 1), (True,)):
        with pytest.raises(UserError, match="--seeds"):
            check_seeds(seeds)
    with pytest.raises(UserError, match="--seeds"):
        run_experiment(ExperimentConfig(seeds=(2, 2), out=tmp_path), note=print)
    # --report-only on a file that is not an experiment's results: one line
    (tmp_path / "o").mkdir(exist_ok=True)
    for content in ("[1, 2]", json.dumps({"format": "asvnav-experiment", "format_version": 99}),
                    "{", "[" * 5000 + "]" * 5000,  # nested past the recursion limit
                    # the right format and version, and nothing else (KeyError before)
                    json.dumps({"format": "asvnav-experiment", "format_version": 1})):
        (tmp_path / "o" / "results.json").write_text(content)
        assert main(["experiment", "--report-only", "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("asvnav: error:"), err
    (tmp_path / "o" / "results.json").unlink()
    os.mkfifo(tmp_path / "o" / "results.json")  # reading it would block for ever
    assert main(["experiment", "--report-only", "--out", str(tmp_path / "o")]) == 2
    assert "not a regular file" in capsys.readouterr().err


def test_results_are_written_before_the_figures(tmp_path, capsys, monkeypatch):
    """A failure while drawing (a full disk here) loses no evaluation: results.json is on
    disk before the first figure is drawn."""
    import errno

    from asvnav.experiments import figures

    def disk_full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(figures, "draw_figures", disk_full)
    out = tmp_path / "o"
    assert main(["experiment", "--set", "no-obstacles", "--episodes-per-level", "1",
                 "--methods", "apf", "--models", str(MODELS), "--out", str(out),
                 "--no-progress"]) == 2
    assert "No space left on device" in capsys.readouterr().err
    results = json.loads((out / "results.json").read_text())
    assert results["sets"]["no-obstacles"]["methods"]["apf"]["summary"]


def test_command_reproduces_the_seeds():
    import shlex

    from asvnav.cli import build_parser

    for cfg, want in ((ExperimentConfig(seeds=(3, 1, 4)), [3, 1, 4]),
                      (ExperimentConfig(seed=5), [5]), (ExperimentConfig(), [0])):
        assert cfg.seeds == tuple(want) and cfg.seed == want[0]
        argv = shlex.split(cfg.command())[1:]
        args = build_parser(argv).parse_args(argv)
        assert (args.seeds if args.seeds is not None else [args.seed]) == want


def test_paired_over_seeds_counts_hand_built_pairs():
    from asvnav.experiments.stats import paired_over_seeds, sign_test_p

    def eps(successes, level=4):
        return [{"scenario": f"s:{i}", "level": level, "success": ok}
                for i, ok in enumerate(successes)]

    left = {0: eps([True, True, False]), 1: eps([True, False, False])}
    right = {0: eps([True, False, False]), 1: eps([False, False, True])}
    row = paired_over_seeds(left, right)["4"]
    assert row == {"pairs": 6, "both": 1, "only_left": 2, "only_right": 1, "neither": 2,
                   "p": sign_test_p(2, 1)}
    with pytest.raises(ValueError, match="same seeds"):
        paired_over_seeds(left, {0: right[0]})
    with pytest.raises(ValueError, match="scenario"):
        paired_over_seeds({0: left[0]}, {0: list(reversed(right[0]))})
    with pytest.raises(ValueError, match="episodes"):
        paired_over_seeds({0: left[0]}, {0: right[0][:2]})


def test_fig4_over_seeds_draws_means_and_min_max(seeded, tmp_path):
    results, _, _, _ = seeded
    drawn = F.fig4(results, tmp_path / "fig4.png")
    per_method = results["sets"]["obstacles"]["methods"]
    for m, res in per_method.items():
        over = res["over_seeds"]
        assert drawn["success_rate"]["obstacles"][m] == pytest.approx(
            [over[str(lv)]["success_mean"] for lv in range(5)], abs=1e-12)
    ranges = drawn["success_range"]["obstacles"]
    assert set(ranges) == {"adaptive-iqn"}  # APF ran once: no whiskers
    over = per_method["adaptive-iqn"]["over_seeds"]
    want = [[over[str(lv)]["success_min"], over[str(lv)]["success_max"]] for lv in range(5)]
    assert np.allclose(ranges["adaptive-iqn"], want, atol=1e-12)
    assert _png_pixels(tmp_path / "fig4.png").std() > 20


def test_docs_targets_are_read_as_regular_files_and_written_whole(tmp_path):
    """A --docs target that is a FIFO is a one-line error (reading it would block at the
    end of a long run); a Markdown file is rewritten through a temporary file."""
    from asvnav.experiments.safety import BEGIN, END, write_block

    fifo = tmp_path / "results.md"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="not a regular file"):
        write_block(fifo, BEGIN + "x" + END)
    md = tmp_path / "ok.md"
    md.write_text("# results\n")
    write_block(md, BEGIN + "first" + END)
    write_block(md, BEGIN + "second" + END)
    assert md.read_text() == "# results\n\n" + BEGIN + "second" + END + "\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.md", "results.md"]


def test_models_default_to_the_shipped_ones_outside_a_clone(tmp_path, monkeypatch):
    """`experiment` without --models: models/ of the working directory if it holds a model,
    else the shipped models (an installed wheel run from anywhere), never a silent skip."""
    from asvnav.experiments.commands import _models_dir
    from asvnav.policies.learned import shipped_models_dir

    monkeypatch.chdir(tmp_path)
    assert _models_dir(None) == shipped_models_dir()
    assert (shipped_models_dir() / "iqn.onnx").is_file()
    (tmp_path / "models").mkdir()
    assert _models_dir(None) == shipped_models_dir()  # an empty models/ is not a clone's
    (tmp_path / "models" / "dqn.onnx").write_bytes(b"")
    assert _models_dir(None) == Path("models")
    assert _models_dir("elsewhere") == Path("elsewhere")


def test_report_only_with_a_400_digit_figure_is_one_line(run, tmp_path, capsys):
    """results.json with an integer too large for a float as a figure: one line (an
    OverflowError traceback before)."""
    results, _, _ = run
    out = tmp_path / "o"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({**results, "wall_time_s": 10**400}))
    capsys.readouterr()
    assert main(["experiment", "--report-only", "--out", str(out), "--docs",
                 str(tmp_path / "r.md")]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "incomplete or damaged results (OverflowError" in err


def test_experiment_keeps_an_existing_results_file_unless_overwrite(tmp_path, capsys):
    """A rerun into the same --out is refused before it evaluates (a dangling link counts
    too), and the old results.json is kept; with --overwrite it is replaced."""
    out = tmp_path / "o"
    out.mkdir()
    argv = ["experiment", "--set", "no-obstacles", "--episodes-per-level", "1", "--methods",
            "apf", "--models", str(MODELS), "--out", str(out), "--no-progress"]
    (out / "results.json").symlink_to(tmp_path / "nowhere")
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "results.json exists: refusing to overwrite" in err[0], err
    assert (out / "results.json").is_symlink() and not (tmp_path / "nowhere").exists()
    (out / "results.json").unlink()
    (out / "results.json").write_text("an hour of work")
    assert main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "results.json").read_text() == "an hour of work"
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]
    assert main([*argv, "--overwrite"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["sets"]["no-obstacles"]["methods"]["apf"]["summary"]
