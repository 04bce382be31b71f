"""`asvnav safety` end to end, on small sets generated here: its per-seed and over-seed
figures are those of `asvnav evaluate` with the same seeds, its episode-by-episode pairing
counts what the episodes say, its report is rewritten from results.json alone, and its bad
inputs are one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from asvnav.cli import main

SEEDS = ["0", "1", "2"]
METHODS = ["adaptive-iqn", "adaptive-iqn+shield"]


def _sign_test_p(a: int, b: int) -> float:
    """Two-sided exact sign test of a against b discordant pairs."""
    n = a + b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(a, b) + 1)) / 2**n
    return min(1.0, 2 * tail)


@pytest.fixture(scope="module")
def sets(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("safety_sets")
    out = {"hard.json": d / "hard.json", "open.json": d / "sub" / "open.json"}
    # level 4 with obstacles: the shipped adaptive IQN fails some of these on its own
    assert main(["sim", "generate", "--count", "6", "--level", "4", "--obstacles", "--seed",
                 "77", "--out", str(out["hard.json"]), "--no-progress"]) == 0
    assert main(["sim", "generate", "--count", "2", "--level", "0", "--seed", "6", "--out",
                 str(out["open.json"]), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def run(sets, tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("safety_run")
    docs = d / "docs" / "results.md"
    docs.parent.mkdir()
    docs.write_text("# Results\n\nkept above\n")
    assert main(["safety", "--scenarios", *map(str, sets.values()), "--methods", *METHODS,
                 "--seeds", *SEEDS, "--workers", "1", "--no-progress", "--out",
                 str(d / "out"), "--docs", str(docs)]) == 0
    return {"dir": d, "docs": docs,
            "results": json.loads((d / "out" / "results.json").read_text())}


def test_safety_figures_are_those_of_evaluate_with_the_same_seeds(sets, run, tmp_path):
    res = run["results"]
    assert res["seeds"] == [0, 1, 2] and list(res["methods"]) == METHODS
    assert list(res["sets"]) == list(sets)
    base_rates = []
    for name, path in sets.items():
        got = res["sets"][name]
        assert got["episodes"] == {"hard.json": 6, "open.json": 2}[name]
        outcomes = {}
        for method in METHODS:
            ev = tmp_path / f"{name}-{method}.json"
            argv = ["evaluate", "--scenarios", str(path), "--policy", "adaptive-iqn",
                    "--seeds", *SEEDS, "--workers", "1", "--no-progress",
                    "--no-trajectories", "--out", str(ev)]
            assert main(argv + (["--shield"] if method.endswith("+shield") else [])) == 0
            want = json.loads(ev.read_text())
            mine = got["methods"][method]
            assert mine["over_seeds"] == want["summary_over_seeds"]
            for s in SEEDS:
                assert mine["per_seed"][s] == want["per_seed"][s]["summary"]
            outcomes[method] = {(s, e["index"]): e["success"]
                                for s in SEEDS for e in want["per_seed"][s]["episodes"]}
            if method == "adaptive-iqn":
                base_rates += [mine["per_seed"][s]["all"]["success_rate"] for s in SEEDS]
            # the spread over seeds is that of the per-seed rates
            rates = [mine["per_seed"][s]["all"]["success_rate"] for s in SEEDS]
            assert mine["over_seeds"]["all"]["success_mean"] == pytest.approx(np.mean(rates))
            assert mine["over_seeds"]["all"]["success_std"] == pytest.approx(
                np.std(rates, ddof=1))
        # the pairing, counted here from the two methods' episodes
        shielded, base = outcomes["adaptive-iqn+shield"], outcomes["adaptive-iqn"]
        assert shielded.keys() == base.keys()
        only_s = sum(shielded[k] and not base[k] for k in base)
        only_b = sum(base[k] and not shielded[k] for k in base)
        pair = got["paired"]["adaptive-iqn+shield"]
        assert pair["base"] == "adaptive-iqn"
        (level, counts), = pair["levels"].items()  # each set has one level
        assert counts["pairs"] == len(base) == 3 * got["episodes"]
        assert (counts["only_left"], counts["only_right"]) == (only_s, only_b)
        assert counts["p"] == pytest.approx(_sign_test_p(only_s, only_b))
    # the check means something only if the base method fails some episodes here
    assert min(base_rates) < 1.0


def test_safety_targets_follow_the_figures(run):
    targets = run["results"]["targets"]
    hard = run["results"]["sets"]["hard.json"]["methods"]
    s, b = (hard[m]["over_seeds"]["4"] for m in ("adaptive-iqn+shield", "adaptive-iqn"))
    check = next(t for t in targets
                 if t["check"] == "hard.json level 4: adaptive-iqn+shield success >= "
                 "adaptive-iqn")
    assert (check["value"], check["base"]) == (s["success_mean"], b["success_mean"])
    assert check["holds"] == (s["success_mean"] >= b["success_mean"])
    rise = next(t for t in targets if t["check"].startswith("hard.json level 4") and
                "time (median)" in t["check"])
    assert rise["value"] == pytest.approx(s["time_median_mean"] / b["time_median_mean"] - 1)
    # the fixed floors are for the paper's set names only
    assert not any("90%" in t["check"] or "95%" in t["check"] for t in targets)


def test_safety_report_goes_into_the_docs_and_is_rewritten_from_results_alone(run, capsys):
    docs, out = run["docs"], run["dir"] / "out"
    text = docs.read_text()
    assert text.startswith("# Results\n\nkept above\n")
    assert text.count("<!-- safety:begin -->") == 1 and text.count("<!-- safety:end -->") == 1
    hard = run["results"]["sets"]["hard.json"]["methods"]["adaptive-iqn"]["over_seeds"]["4"]
    assert f"{100 * hard['success_mean']:.1f}% +- {100 * hard['success_std']:.1f}" in text
    assert "![Success rate per level" in text
    from PIL import Image

    for png in (out / "safety_success.png", docs.parent / "figures" / "safety_success.png",
                docs.parent / "figures" / "safety_decision.png"):
        assert np.asarray(Image.open(png).convert("L")).std() > 10, png
    # --report-only: the same block, from results.json, with no scenario file at hand
    capsys.readouterr()
    assert main(["safety", "--report-only", "--out", str(out), "--docs", str(docs)]) == 0
    assert docs.read_text() == text
    assert "Generated by `asvnav " in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0", "0"], "--seeds repeats a seed"),
    (["--methods", "apf", "--shield-margin", "2"],
     "--shield-margin: only with a +shield method in --methods"),
    (["--scenarios", "{a}", "{b}"], "two files have the same name"),
    (["--scenarios", "{a}", "--methods", "no-such-policy"], "cannot create policy"),
    (["--scenarios", "{missing}"], "missing.json"),
    (["--report-only"], "results.json"),
    (["--shield-margin", "x"], "invalid float value"),
])
def test_safety_bad_input_is_one_line(tmp_path, capsys, argv, message):
    a, b = tmp_path / "a" / "x.json", tmp_path / "b" / "x.json"
    for f in (a, b):
        f.parent.mkdir()
        assert main(["sim", "generate", "--count", "1", "--level", "0", "--out", str(f),
                     "--no-progress"]) == 0
    argv = [x.format(a=a, b=b, missing=tmp_path / "missing.json") for x in argv]
    capsys.readouterr()
    try:
        rc = main(["safety", *argv, "--out", str(tmp_path / "out"), "--no-progress"])
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err.strip()
    # one line of error (argparse's usage before it)
    assert rc == 2 and message in err.splitlines()[-1] and "Traceback" not in err, err
    assert len(err.splitlines()) == 1 or err.startswith("usage: asvnav safety")
    assert not (tmp_path / "out" / "results.json").exists()
