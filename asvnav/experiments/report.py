"""docs/results.md, generated from an experiment's results dict (results.json).

The Targets section checks, from the numbers:
(a) asvnav's adaptive IQN succeeds at least as often as the reference adaptive IQN on every
    level of both sets;
(b) in the congested levels (3, 4) of both sets, adaptive IQN >= greedy IQN, and greedy IQN
    > DQN, APF and RVO (strictly);
and says for each whether it holds, does not hold, or was not evaluated (and why).

With 3 or more seeds every check compares the mean success rates over the seeds (a
deterministic method's one run stands for every seed); with fewer, the first seed's rates.
The report says which. The paired tests pair every seed's episodes.

An existing `asvnav safety` block (`<!-- safety:begin -->` ... `<!-- safety:end -->`) in
the Markdown file is kept.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from asvnav.experiments.figures import FIGURE_FILES, level_keys, vessel_counts
from asvnav.experiments.protocol import (
    CONGESTED_LEVELS,
    LABELS,
    METHOD_ORDER,
    SEEDS_RULE,
    SETS,
    over_seeds,
    results_seeds,
    seed_runs,
)
from asvnav.experiments.stats import paired_over_seeds, sign_test_p
from asvnav.paths import copy_file_atomic, read_document, write_bytes_atomic

__all__ = ["compare", "paired", "render", "sign_test_p", "targets", "write_report"]

HOLDS, FAILS, NOT_EVALUATED = "holds", "does not hold", "not evaluated"
#: Seeds from which the targets are judged on the means over seeds.
MIN_SEEDS_FOR_MEANS = 3


def judged_on_means(results: dict[str, Any]) -> bool:
    """Whether the targets compare means over seeds (3 or more seeds) or first-seed rates."""
    return len(results_seeds(results)) >= MIN_SEEDS_FOR_MEANS


def basis(results: dict[str, Any]) -> str:
    """What the targets compare, in words."""
    seeds = results_seeds(results)
    if judged_on_means(results):
        return (f"the mean success rate over seeds {' '.join(map(str, seeds))} (a "
                "deterministic method's one run stands for every seed)")
    return (f"the success rate with seed {seeds[0]} alone (fewer than "
            f"{MIN_SEEDS_FOR_MEANS} seeds; run with `--seeds 0 1 2` to judge on means)")


def _rate(results: dict[str, Any], set_name: str, method: str, level: str) -> float | None:
    try:
        res = results["sets"][set_name]["methods"][method]
        if judged_on_means(results):
            return float(over_seeds(res)[level]["success_mean"])
        return float(res["summary"][level]["success_rate"])
    except KeyError:
        return None


def short_reason(reason: str) -> str:
    """A skip reason without its advice in parentheses."""
    return reason.split(" (")[0]


def _why_missing(results: dict[str, Any], set_name: str, method: str) -> str:
    if set_name not in results["sets"]:
        return f"the {set_name} set was not run"
    if method in results.get("skipped", {}):
        return f"{method} skipped: {short_reason(results['skipped'][method])}"
    return f"{method} was not asked for"


def _pct(x: float | None, digits: int = 0) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{100 * x:.{digits}f}%"


def compare(results: dict[str, Any], set_name: str, level: str, left: str, right: str,
            strict: bool) -> tuple[str, str]:
    """(status, text) of the check rate(left) >= rate(right) (> if strict); for a check
    that was not evaluated, text is the reason."""
    op = ">" if strict else ">="
    a, b = _rate(results, set_name, left, level), _rate(results, set_name, right, level)
    what = f"{set_name} level {level}: {left} {op} {right}"
    if a is None or b is None:
        missing = left if a is None else right
        return NOT_EVALUATED, _why_missing(results, set_name, missing)
    ok = a > b if strict else a >= b
    digits = 1 if judged_on_means(results) else 0
    return (HOLDS if ok else FAILS), (f"{what}: {_pct(a, digits)} vs {_pct(b, digits)}, "
                                      f"{'yes' if ok else 'NO'}")


def _verdict(statuses: list[str]) -> str:
    if FAILS in statuses:
        return FAILS
    if NOT_EVALUATED in statuses:
        return NOT_EVALUATED
    return HOLDS


def targets(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The Targets checks: {"a"|"b"|"b-ref": {"verdict": ..., "checks": [(status, text)]}}.

    Levels come from the runs; a set that was not run is 'not evaluated'."""
    out: dict[str, dict[str, Any]] = {}
    checks_a: list[tuple[str, str]] = []
    for set_name in SETS:
        if set_name not in results["sets"]:
            checks_a.append((NOT_EVALUATED, f"the {set_name} set was not run"))
            continue
        any_method = next(iter(results["sets"][set_name]["methods"].values()))
        for level in level_keys(any_method["summary"]):
            checks_a.append(compare(results, set_name, level, "adaptive-iqn",
                                    "ref-adaptive-iqn", strict=False))
    out["a"] = {"title": "(a) asvnav adaptive IQN >= reference adaptive IQN, every level of "
                "both sets", "checks": checks_a}
    for key, prefix in (("b", ""), ("b-ref", "ref-")):
        checks: list[tuple[str, str]] = []
        for set_name in SETS:
            if set_name not in results["sets"]:
                checks.append((NOT_EVALUATED, f"the {set_name} set was not run"))
                continue
            for lv in CONGESTED_LEVELS:
                level = str(lv)
                checks.append(compare(results, set_name, level, f"{prefix}adaptive-iqn",
                                      f"{prefix}iqn", strict=False))
                for other in (f"{prefix}dqn", "apf", "rvo"):
                    checks.append(compare(results, set_name, level, f"{prefix}iqn", other,
                                          strict=True))
        title = ("(b) adaptive IQN >= greedy IQN > DQN, APF, RVO in the congested levels "
                 "(3, 4) of both sets")
        if prefix:
            title = ("(b, reference models, for comparison) reference adaptive IQN >= "
                     "reference greedy IQN > reference DQN, APF, RVO in levels 3, 4")
        out[key] = {"title": title, "checks": checks}
    for value in out.values():
        value["verdict"] = _verdict([s for s, _ in value["checks"]])
    return out


def paired(results: dict[str, Any], set_name: str, left: str,
           right: str) -> dict[str, dict[str, Any]] | None:
    """Episode-by-episode comparison of two methods on the same scenarios, per level, over
    every seed's pairs (`paired_over_seeds`): {level: {"pairs", "both", "only_left",
    "only_right", "neither", "p"}}, or None if either method was not run on the set."""
    methods = results["sets"].get(set_name, {}).get("methods", {})
    if left not in methods or right not in methods:
        return None
    seeds = results_seeds(results)
    return paired_over_seeds(seed_runs(methods[left], seeds), seed_runs(methods[right], seeds))


def _paired_table(results: dict[str, Any]) -> list[str]:
    """Markdown: asvnav vs reference adaptive IQN, scenario by scenario (empty if not run)."""
    rows = []
    for set_name in SETS:
        cmp = paired(results, set_name, "adaptive-iqn", "ref-adaptive-iqn")
        for level, r in (cmp or {}).items():
            rows.append(f"| {set_name} | {level} | {r['pairs']} | {r['both']} | "
                        f"{r['only_left']} | {r['only_right']} | {r['neither']} | "
                        f"{r['p']:.2g} |")
    if not rows:
        return []
    seeds = results_seeds(results)
    over = (f" Every seed's episodes are paired with the same seed's of the other method "
            f"(seeds {' '.join(map(str, seeds))}: {len(seeds)} pairs per scenario)."
            if len(seeds) > 1 else "")
    return ["Target (a) scenario by scenario: both adaptive IQNs run the same episodes, so "
            "the difference per level is in the episodes only one of them solves. p is the "
            "two-sided exact McNemar (sign) test on those; a small p (< 0.05) means the "
            f"difference is unlikely to be noise.{over}", "",
            "| set | level | pairs | both succeed | only asvnav | only reference | "
            "neither | p |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
            *rows, ""]


def _stat(s: dict[str, Any], digits: int = 1) -> str:
    if s["median"] is None:
        return "-"
    return f"{s['median']:.{digits}f} [{s['q1']:.{digits}f}, {s['q3']:.{digits}f}]"


def _collisions(s: dict[str, Any]) -> str:
    """All collisions, then (with obstacles / between vessels) where the summary has them."""
    if "collisions_obstacle" not in s:
        return str(s["collisions"])
    return f"{s['collisions']} ({s['collisions_obstacle']} / {s['collisions_vessel']})"


def _level_table(results: dict[str, Any], set_name: str, level: str) -> list[str]:
    """One seed: the first seed's summary. Several: the means and spread over seeds."""
    if len(results_seeds(results)) > 1:
        return _level_table_seeds(results, set_name, level)
    lines = ["| method | success | episodes | collisions (with obstacles / between vessels) | "
             "timeouts | vessels reached | time (s): median [q1, q3] | "
             "energy: median [q1, q3] |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    per_method = results["sets"][set_name]["methods"]
    for m in METHOD_ORDER:
        label = LABELS.get(m, m)
        if m in per_method:
            s = per_method[m]["summary"][level]
            lines.append(f"| {label} | {100 * s['success_rate']:.1f}% | {s['episodes']} | "
                         f"{_collisions(s)} | {s['timeouts']} | "
                         f"{s['vessels_reached']}/{s['vessels']} | {_stat(s['time'])} | "
                         f"{_stat(s['energy'])} |")
        elif m in results.get("skipped", {}):
            lines.append(f"| {label} | not evaluated: "
                         f"{short_reason(results['skipped'][m])} | | | | | | |")
    return lines


def _runs(res: dict[str, Any]) -> str:
    n = len(res.get("seeds") or [None])
    return f"{n} seeds" if n > 1 else "1 (deterministic)" if res.get("stochastic") is False \
        else "1"


def _level_table_seeds(results: dict[str, Any], set_name: str, level: str) -> list[str]:
    """Per method: runs, success mean +- sd [min, max] over seeds, and the means per seed
    of the collisions with obstacles, between vessels, the timeouts, the median time and
    energy."""
    lines = ["| method | runs | success: mean ± sd [min, max] | episodes per run | "
             "vessel-obstacle collisions | vessel-vessel collisions | timeouts | "
             "time (s): median | energy: median |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    per_method = results["sets"][set_name]["methods"]
    for m in METHOD_ORDER:
        label = LABELS.get(m, m)
        if m in per_method:
            s = over_seeds(per_method[m])[level]

            def num(x: float | None) -> str:
                return "-" if x is None else f"{x:.1f}"

            rate = f"{100 * s['success_mean']:.1f}%"
            if s["seeds"] > 1:
                rate += (f" ± {100 * s['success_std']:.1f} [{100 * s['success_min']:.0f}, "
                         f"{100 * s['success_max']:.0f}]")
            else:
                rate += " (one run)"
            lines.append(
                f"| {label} | {_runs(per_method[m])} | {rate} | {s['episodes']} | "
                f"{s['collisions_obstacle_mean']:.1f} | {s['collisions_vessel_mean']:.1f} | "
                f"{s['timeouts_mean']:.1f} | {num(s['time_median_mean'])} | "
                f"{num(s['energy_median_mean'])} |")
        elif m in results.get("skipped", {}):
            lines.append(f"| {label} | not evaluated: "
                         f"{short_reason(results['skipped'][m])} | | | | | | | |")
    return lines


def _minutes(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{seconds:.1f} s"


def render(results: dict[str, Any], figures: dict[str, Any], command: str) -> str:
    """The Markdown text of docs/results.md. figures: {fig: {"file": name} | {"skipped"}}."""
    L: list[str] = []
    L += ["# Results: the paper's experiments (section V) on asvnav", "",
          "Generated by `asvnav experiment` from `results.json`; do not edit by hand. "
          "Regenerate with:", "",
          "<!-- doc-test: skip (the command that wrote this file: it rewrites it) -->",
          "```bash", command, "```", ""]
    L.append(f"Wall time of that command on this machine: **{_minutes(results['wall_time_s'])}** "
             f"({results['cpu_count']} cores, {results['workers']} worker processes; "
             f"evaluation {_minutes(results['evaluation_wall_time_s'])}, the rest is model "
             "import, the Fig. 5/6 reruns and drawing).")
    n = results["episodes_per_level"]
    seeds = results_seeds(results)
    if len(seeds) > 1:
        seed_text = (f"seeds {' '.join(map(str, seeds))}: "
                     f"{SEEDS_RULE.format(first=seeds[0])}. The per-level tables give the "
                     "mean and spread over the seeds, and the collisions and timeouts per "
                     f"run of {n} episodes on average; Fig. 4 to 6 show the seed-{seeds[0]} "
                     "runs (Fig. 4's success bars: means over seeds, min-max whiskers)")
    else:
        seed_text = f"seed {seeds[0]}"
    L += ["", f"asvnav {results['asvnav_version']}, {seed_text}. The first "
          f"{results['episodes_per_level']} scenarios of each level of each set, time limit "
          f"{results['time_limit']} actions of 0.5 s. An episode succeeds only if every "
          "vessel reaches its goal in time; time and energy are over the vessels that "
          f"reached their goal. With n = {n} episodes per level a success rate has a standard "
          f"error of up to {50 / math.sqrt(n):.0f} percentage points, so differences of that "
          "size are within noise.", ""]
    L += ["## Methods", "", "| method | source | model | model id | randomness |",
          "| --- | --- | --- | --- | --- |"]
    for info in sorted(results["methods"], key=lambda i: METHOD_ORDER.index(i["name"])):
        model = f"`{info['origin']}`" if info["origin"] else "-"
        randomness = {True: "stochastic: one run per seed",
                      False: "deterministic: one run for every seed"}.get(
                          info.get("stochastic"), "-")
        L.append(f"| {info['label']} (`{info['name']}`) | {info['source']} | {model} | "
                 f"{info['model_id'] or '-'} | {randomness} |")
    for name in sorted(results.get("skipped", {}), key=METHOD_ORDER.index):
        L.append(f"| {LABELS.get(name, name)} (`{name}`) | not evaluated | "
                 f"{results['skipped'][name]} | - | - |")
    L += ["", "Reference models are the authors' published checkpoints converted with "
          "`asvnav import-reference`; they are not asvnav's models. Greedy IQN uses phi = 1, "
          "adaptive IQN phi = min(1, d_min / 10); both sample K = 32 quantiles at random "
          "(seeded) per decision.", ""]
    L += ["## Targets", "", f"Judged on {basis(results)}.", ""]
    for t in targets(results).values():
        L.append(f"- **{t['title']}: {t['verdict']}.**")
        reasons: dict[str, int] = {}
        for status, text in t["checks"]:
            if status == NOT_EVALUATED:
                reasons[text] = reasons.get(text, 0) + 1
                continue
            L.append(f"  - {'holds' if status == HOLDS else 'FAILS'}: {text}")
        for reason, n in reasons.items():
            L.append(f"  - not evaluated ({n} comparison{'s' * (n > 1)}): {reason}")
    L.append("")
    L += _paired_table(results)
    for set_name, set_result in results["sets"].items():
        L += [f"## Set `{set_result['scenarios']}`", ""]
        first = next(iter(set_result["methods"].values()))
        counts = vessel_counts(first["episodes"])
        for level in level_keys(first["summary"]):
            L += [f"### Level {level}: {counts[level]} vessels", ""]
            L += _level_table(results, set_name, level) + [""]
        L += ["### All levels", ""] + _level_table(results, set_name, "all") + [""]
    L += ["## Figures", ""]
    captions = {
        "fig3": "Fig. 3: learning curves of the training runs.",
        "fig4": "Fig. 4: success rate per number of vessels, and travel time and energy of "
                "the vessels that reached their goal (boxes: quartiles, whiskers 1.5 IQR, "
                "fliers hidden); top row with obstacles, bottom row without. Hatched: "
                "reference models.",
        "fig5": "Fig. 5: return distributions (quantile values per action on a fixed grid of "
                "taus) of adaptive vs greedy IQN at two decision instants of the Fig. 6 "
                "episode; gold: chosen action, diamonds: means.",
        "fig6": "Fig. 6: trajectories in one congested episode, one panel per method.",
    }
    if len(seeds) > 1:
        captions["fig4"] = captions["fig4"].replace(
            "Hatched:", f"Success: mean over seeds, whiskers min-max; boxes: seed {seeds[0]}. "
            "Hatched:")
    rules = {"fig5": results.get("fig5", {}).get("rule"),
             "fig6": results.get("fig6", {}).get("rule")}
    for name in ("fig4", "fig6", "fig5", "fig3"):
        st = figures.get(name, {"skipped": "not drawn"})
        L.append(f"### {captions[name].split(':')[0]}")
        L.append("")
        if "skipped" in st:
            L += [f"Not drawn: {st['skipped']}.", ""]
            continue
        L += [f"![{captions[name]}](figures/{st['file']})", "", captions[name]]
        if rules.get(name):
            extra = ""
            if name == "fig6":
                f6 = results["fig6"]
                extra = (f" Chosen: `{f6['scenario']}` (episode {f6['position']}); the other "
                         f"methods lose {f6['failed_vessels_other_methods']} vessels in it. "
                         "Chosen to illustrate, not a random sample.")
            L.append(f"Selection rule: {rules[name]}.{extra}")
        L.append("")
    return "\n".join(L)


def write_report(results: dict[str, Any], figures: dict[str, Any], figures_dir: Path,
                 md_path: Path, command: str) -> Path:
    """Write md_path and copy the drawn PNGs from figures_dir to <md dir>/figures/; the
    `asvnav safety` block of an existing md_path is kept, at the end."""
    md_path.parent.mkdir(parents=True, exist_ok=True)
    dest = md_path.parent / "figures"
    dest.mkdir(parents=True, exist_ok=True)
    for name, file in FIGURE_FILES.items():
        if "file" in figures.get(name, {}):
            copy_file_atomic(figures_dir / file, dest / file)
        else:
            (dest / file).unlink(missing_ok=True)
    text = render(results, figures, command) + "\n"
    from asvnav.experiments.safety import BEGIN, END

    old = read_document(md_path)
    if BEGIN in old and END in old.split(BEGIN, 1)[1]:  # keep `asvnav safety`'s block
        block = BEGIN + old.split(BEGIN, 1)[1].split(END, 1)[0] + END
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    write_bytes_atomic(md_path.resolve(), text.encode())  # through a symlink, as before
    return md_path
