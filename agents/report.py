"""The benchmark's report, written from the files ``wmr-benchmark`` writes (no rollout is run again).

``python -m agents.report`` reads the shipped benchmark in ``agents/models/`` (``benchmark-episodes.csv``,
``benchmark.csv``, ``statistics.csv``) and writes:

- ``agents/models/headline.md``: one row per policy (the baselines and every family in the files): the held-out
  cost ratio to ADRC+MPC (IQM over seeds x episodes, 95 % stratified-bootstrap interval), the probability that an
  episode costs less than ADRC+MPC's, and the compute per control step. ``README.md``'s results table is this file
  (between ``<!-- include: agents/models/headline.md -->`` and ``<!-- end include -->``, filled in by this command).
- ``scores.md``, ``statistics.md``, ``training.md`` and ``BENCHMARK.md`` (all of them and the raw metrics) beside it;
- the held-out scores of each family's model card (``agents/models/<family>/README.md``, between
  ``<!-- scores:start -->`` and ``<!-- scores:end -->``).

``python -m agents.report --from results/agents`` first copies a ``wmr-benchmark --out results/agents`` run (its
``episodes.csv``, ``summary.csv``, ``statistics.csv`` and ``figures/``) into ``agents/models/``: the step after
``make run`` that publishes its numbers. With ``--merge`` only the run's families replace (or join) the shipped
ones: ``wmr-benchmark --policy agents/models/<new family> --out results/new`` and then
``python -m agents.report --from results/new --merge`` add a family without benchmarking the others again.

Every family found in the files is reported, in the files' order; nothing here names one.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import shutil
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = Path(__file__).resolve().parent / "models"
#: What ``wmr-benchmark`` calls each file, and what its shipped copy in ``agents/models`` is called.
FILES = {
    "episodes": ("episodes.csv", "benchmark-episodes.csv"),
    "summary": ("summary.csv", "benchmark.csv"),
    "statistics": ("statistics.csv", "statistics.csv"),
}
BASELINE = "adrc-mpc"
PAPER_GROUP = "paper"
#: Headline table's header, which :func:`headline_markdown` writes and the tests check.
HEADLINE_HEADER = (
    "| policy | seeds | held-out cost / ADRC+MPC's, IQM [95 % CI] | P(better than ADRC+MPC) [95 % CI] "
    "| worst episode's cost ratio | compute per step [ms] | normalized score, IQM |"
)
INCLUDE = re.compile(r"(<!-- include: (?P<path>[^ ]+?) -->\n)(?P<body>.*?)(<!-- end include -->)", re.S)


# --- reading ---------------------------------------------------------------------------------------------------


def _value(text: str) -> Any:
    if text in ("True", "False"):
        return text == "True"
    try:
        number = float(text)
    except ValueError:
        return text
    return int(number) if re.fullmatch(r"-?\d+", text) else number


def read_csv(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a CSV file with numbers as numbers (and ``True``/``False`` as bools)."""
    with open(path, newline="") as f:
        return [{k: _value(v) for k, v in row.items()} for row in csv.DictReader(f)]


def find_file(directory: str | Path, kind: str) -> Path:
    """The ``kind`` file (``episodes``, ``summary`` or ``statistics``) of a benchmark directory, under either its
    ``wmr-benchmark`` name or its shipped name.

    :raises FileNotFoundError: neither exists.
    """
    for name in FILES[kind]:
        path = Path(directory) / name
        if path.is_file():
            return path
    raise FileNotFoundError(f"{str(directory)!r} has neither {' nor '.join(FILES[kind])}; run wmr-benchmark first")


def held_out_group(statistics: Sequence[dict[str, Any]]) -> str:
    """The statistics' held-out group: the first group that is not the paper scenarios'."""
    groups = list(dict.fromkeys(s["group"] for s in statistics))
    others = [g for g in groups if g != PAPER_GROUP]
    if not others:
        raise ValueError(f"the statistics have no held-out group, only {groups}")
    return others[0]


# --- tables ----------------------------------------------------------------------------------------------------


def cost_ratio_intervals(
    episodes: Sequence[dict[str, Any]], group_labels: Iterable[str], reps: int = 2000, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """Per family, the IQM of the per-episode cost ratio to ADRC+MPC over runs x episodes of the scenarios
    ``group_labels``, with its 95 % stratified-bootstrap interval (:func:`agents.statistics.iqm_interval`; a family
    of one run is its own interval)."""
    from agents.statistics import iqm, iqm_interval

    labels = set(group_labels)
    rows = [e for e in episodes if e["scenario"] in labels]
    tasks = sorted({(e["scenario"], e["seed"]) for e in rows if e["family"] == BASELINE})
    ratio: dict[str, dict[Any, dict[tuple[str, int], float]]] = defaultdict(lambda: defaultdict(dict))
    for e in rows:
        ratio[e["family"]][e["run"]][(e["scenario"], e["seed"])] = float(e["cost_ratio"])
    matrices = {f: np.array([[runs[r][t] for t in tasks] for r in sorted(runs, key=str)]) for f, runs in ratio.items()}
    sampled = {f: m for f, m in matrices.items() if m.shape[0] > 1 and np.all(np.isfinite(m))}
    out = iqm_interval(sampled, reps, seed) if sampled else {}
    for f, m in matrices.items():
        if f not in out:
            point = iqm(m) if np.all(np.isfinite(m)) else math.nan
            out[f] = (point, point, point)
    return out


def headline_rows(
    statistics: Sequence[dict[str, Any]], episodes: Sequence[dict[str, Any]], reps: int = 2000
) -> list[dict[str, Any]]:
    """One row per policy family of the held-out group, in the statistics' order: seeds, cost ratio [CI],
    P(better) [CI] and the median over its episodes (every scenario) of each episode's median compute per step."""
    group = held_out_group(statistics)
    labels = {e["scenario"] for e in episodes if e["scenario"] == group}
    intervals = cost_ratio_intervals(episodes, labels, reps)
    compute: dict[str, list[float]] = defaultdict(list)
    for e in episodes:
        compute[e["family"]].append(float(e["compute_ms_median"]))
    rows = []
    for s in statistics:
        if s["group"] != group:
            continue
        family = s["policy"]
        worst = max(
            (float(e["cost_ratio"]) for e in episodes if e["family"] == family and e["scenario"] in labels),
            default=math.nan,
        )
        rows.append(
            {
                "policy": family,
                "seeds": int(s["runs"]),
                "episodes": int(s["episodes"]),
                "cost_ratio": intervals[family],
                "worst": worst,
                "score": s["iqm"],
                "p_better": (s["p_improvement"], s["p_improvement_low"], s["p_improvement_high"]),
                "compute_ms": float(np.median(compute[family])) if compute[family] else math.nan,
            }
        )
    return rows


def _interval(values: tuple[float, float, float], fmt: str) -> str:
    point, low, high = values
    if not math.isfinite(point):
        return "n/a"
    return f"{point:{fmt}}" if low == high == point else f"{point:{fmt}} [{low:{fmt}}, {high:{fmt}}]"


def headline_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The headline table: every policy's held-out cost ratio to ADRC+MPC, P(better) and compute per step."""
    lines = [HEADLINE_HEADER, "|---|---|---|---|---|---|---|"]
    for r in rows:
        reference = r["policy"] == BASELINE
        ratio = "1 (the reference)" if reference else _interval(r["cost_ratio"], ".4f")
        better = "-" if reference else _interval(r["p_better"], ".2f")
        worst = "-" if reference else (f"{r['worst']:.4f}" if math.isfinite(r["worst"]) else "n/a: no cost ratio")
        score = (
            f"{r['score']:.4f}"
            if isinstance(r["score"], float) and math.isfinite(r["score"])
            else "n/a: feed-forward not worse"
        )
        lines.append(
            f"| `{r['policy']}` | {r['seeds']} | {ratio} | {better} | {worst} | {r['compute_ms']:.2f} | {score} |"
        )
    n = rows[0]["episodes"] if rows else 0
    lines += [
        "",
        f"Held-out: {n} random references with random disturbances (seeds never used in training or model "
        "selection), at the paper's h = 0.01 s; the interval is over seeds x episodes, and a deterministic "
        "baseline is one run. Compute: the median over the policy's episodes of each episode's median wall "
        "time per control step, the whole controller (a residual's base included). Normalized score: 0 = the "
        "feed-forward, 1 = ADRC+MPC on the same episode.",
    ]
    return "\n".join(lines) + "\n"


def model_card_scores(family: str, statistics: Sequence[dict[str, Any]], episodes: Sequence[dict[str, Any]]) -> str:
    """A family's held-out scores for its model card: per scenario group, the normalized score's IQM [CI],
    P(better) [CI], the share of seed x episode pairs above ADRC+MPC, the IQM cost ratio and the worst episode's
    cost ratio (over the episodes that have one). As in the benchmark's statistics table
    (:func:`agents.statistics.statistics_markdown`), a group without a scored episode says
    :data:`agents.statistics.NO_SCORE` instead of a number, a statistic that does not exist says why, and the
    episodes without a score are counted beside the ones with."""
    from agents.statistics import NO_SCORE, _number, has_score

    lines = [
        "| group | seeds x episodes | normalized score, IQM [95 % CI] | P(better than ADRC+MPC) [95 % CI] | "
        "above 1 | IQM cost ratio | worst episode's cost ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in statistics:
        if s["policy"] != family:
            continue
        labels = (
            {s["group"]}
            if s["group"] != PAPER_GROUP
            else {e["scenario"] for e in episodes if e["family"] == BASELINE} - {g["group"] for g in statistics}
        )
        own = [e for e in episodes if e["family"] == family and e["scenario"] in labels]
        ratios = [float(e["cost_ratio"]) for e in own if has_score(e["cost_ratio"])]
        worst = (
            f"{max(ratios):.4f}"
            if ratios
            else "n/a: adrc-mpc's cost is 0 on every episode"
            if own
            else "n/a: no episode"
        )
        unscored = int(s.get("unscored_episodes") or 0)
        size = f"{s['runs']} x {s['episodes']}" + (f" (+{unscored} without a score)" if unscored else "")
        if not has_score(s["iqm"]):
            cells = [NO_SCORE] * 3 + [_number(s["cost_ratio_iqm"], ".4f", "n/a: no episode with a score")]
        else:
            cells = [
                _interval((s["iqm"], s["ci_low"], s["ci_high"]), ".6f"),
                _interval((s["p_improvement"], s["p_improvement_low"], s["p_improvement_high"]), ".2f"),
                f"{100 * s['share_better']:.0f} %" + (" of those with a score" if unscored else ""),
                _number(s["cost_ratio_iqm"], ".4f", "n/a: adrc-mpc's cost is 0 on an episode"),
            ]
        lines.append(f"| {s['group']} | {size} | " + " | ".join(cells) + f" | {worst} |")
    return "\n".join(lines) + "\n"


def training_markdown(models_dir: Path, families: Sequence[str]) -> str:
    """The families' training, from each seed's ``config.json`` (under ``models_dir``, else under
    ``agents/models``): algorithm, mode, base, residual scale, training period, env steps and wall time."""
    lines = [
        "| agent | algo | mode | base | residual scale | train control_dt [s] | env steps | wall time [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for family in families:
        found = [d for d in (Path(models_dir, family), MODELS_DIR / family) if any(d.glob("*/config.json"))]
        for config_file in sorted(found[0].glob("*/config.json")) if found else []:
            c = json.loads(config_file.read_text())
            run, training = c.get("run", {}), c.get("training", {})
            residual = c.get("mode") == "residual"
            lines.append(
                f"| {family}/{config_file.parent.name} | {c.get('algo')} | {c.get('mode')} | "
                f"{run.get('base') if residual else '-'} | {run.get('residual_scale') if residual else '-'} | "
                f"{c.get('env', {}).get('control_dt', 0.01)} | {training.get('timesteps', '?')} | "
                f"{training.get('wall_time_s', '?')} |"
            )
    return "\n".join(lines) + "\n"


def suite_description(episodes: Sequence[dict[str, Any]], statistics: Sequence[dict[str, Any]]) -> str:
    """One sentence on the suite the files hold: its scenarios and the held-out seeds."""
    group = held_out_group(statistics)
    base = [e for e in episodes if e["family"] == BASELINE]
    paper = list(dict.fromkeys(e["scenario"] for e in base if e["scenario"] != group))
    seeds = sorted({int(e["seed"]) for e in base if e["scenario"] == group})
    span = f"{seeds[0]}-{seeds[-1]}" if seeds else "none"
    return (
        f"Scenarios: {', '.join(paper) or 'none'} (paper disturbance, one episode each) and {len(seeds)} "
        f"held-out random references (`{group}`, random disturbance, seeds {span}), all at h = 0.01 s. "
        "Normalized score: 0 = the feed-forward u_c = u_r, 1 = ADRC+MPC on the same episode "
        "(`agents/statistics.py`)."
    )


def write_report(directory: str | Path = MODELS_DIR, reps: int = 2000) -> list[Path]:
    """Write ``headline.md``, ``scores.md``, ``statistics.md``, ``training.md`` and ``BENCHMARK.md`` into
    ``directory`` from its benchmark files; return the paths written."""
    from agents.benchmark import markdown_table, scores_markdown
    from agents.statistics import per_scenario_scores, statistics_markdown

    out = Path(directory)
    episodes = read_csv(find_file(out, "episodes"))
    summary = read_csv(find_file(out, "summary"))
    statistics = read_csv(find_file(out, "statistics"))
    families = list(dict.fromkeys(s["policy"] for s in statistics))
    scenarios = list(dict.fromkeys(e["scenario"] for e in episodes))
    files = {
        "headline.md": headline_markdown(headline_rows(statistics, episodes, reps)),
        "scores.md": scores_markdown(per_scenario_scores(episodes), scenarios),
        "statistics.md": statistics_markdown(statistics),
        "training.md": training_markdown(out, families),
    }
    from agents.taught import write_taught

    taught = write_taught(out, models_dir=out)
    figures = [
        f
        for f in ("figures/profile-random.png", "figures/profile-paper.png", "figures/learning_curves.png")
        if (out / f).is_file()
    ]
    parts = [
        "# Shipped agents against ADRC+MPC",
        "",
        "Written by `python -m agents.report` from the files of `wmr-benchmark` (`make run` runs it into "
        "`results/agents`; `python -m agents.report --from results/agents` publishes them here). "
        + suite_description(episodes, statistics),
        "",
        "## Headline",
        "",
        files["headline.md"],
        "## Normalized score per scenario (IQM over seeds x episodes; min)",
        "",
        files["scores.md"],
        "## Statistics per scenario group (rliable: IQM, 95 % stratified-bootstrap CI, probability of "
        "improvement over ADRC+MPC)",
        "",
        files["statistics.md"],
    ]
    if figures:
        parts += [" ".join(f"![{Path(f).stem}]({f})" for f in figures), ""]
    parts += [
        "## Training",
        "",
        files["training.md"],
        "## Raw metrics (mean ± std over seeds and episodes)",
        "",
        markdown_table(summary),
    ]
    files["BENCHMARK.md"] = "\n".join(parts)
    written = [taught]
    for name, text in files.items():
        (out / name).write_text(text)
        written.append(out / name)
    return written


# --- blocks in other files -------------------------------------------------------------------------------------


def include_text(path: str | Path, root: str | Path = ROOT) -> str:
    """A file's text as a block includes it: without a leading ``# title`` line, every heading one level deeper,
    ending in one newline."""
    lines = Path(root, path).read_text().strip("\n").split("\n")
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    while lines and not lines[0].strip():
        lines = lines[1:]
    fenced = False
    for i, line in enumerate(lines):
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and re.match(r"#{1,5} ", line):
            lines[i] = "#" + line
    return "\n".join(lines) + "\n"


def fill_includes(text: str, root: str | Path = ROOT) -> str:
    """Every ``<!-- include: PATH -->`` ... ``<!-- end include -->`` block of ``text`` with PATH's text in it
    (:func:`include_text`, PATH relative to ``root``)."""
    return INCLUDE.sub(lambda m: m.group(1) + include_text(m.group("path"), root) + m.group(4), text)


def fill_block(text: str, name: str, body: str) -> str:
    """The ``<!-- NAME:start -->`` ... ``<!-- NAME:end -->`` block of ``text`` with ``body`` in it.

    :raises ValueError: ``text`` has no such block.
    """
    pattern = re.compile(rf"(<!-- {re.escape(name)}:start -->\n).*?(<!-- {re.escape(name)}:end -->)", re.S)
    if not pattern.search(text):
        raise ValueError(f"no <!-- {name}:start --> ... <!-- {name}:end --> block")
    return pattern.sub(lambda m: m.group(1) + body + m.group(2), text)


def update_model_cards(models_dir: str | Path = MODELS_DIR) -> list[Path]:
    """Fill the scores block of every family's model card (a ``README.md`` with a ``scores`` block) from the
    benchmark files in ``models_dir``."""
    models = Path(models_dir)
    episodes = read_csv(find_file(models, "episodes"))
    statistics = read_csv(find_file(models, "statistics"))
    written = []
    for family in dict.fromkeys(s["policy"] for s in statistics):
        card = models / family / "README.md"
        if card.is_file() and "<!-- scores:start -->" in card.read_text():
            card.write_text(fill_block(card.read_text(), "scores", model_card_scores(family, statistics, episodes)))
            written.append(card)
    return written


#: The baselines every benchmark run has; a merged run must agree with the shipped files on them.
ALWAYS_RUN = ("adrc-mpc", "feedforward")


def _family(kind: str, row: dict[str, Any]) -> str:
    return str(row["family"] if kind == "episodes" else row["policy"]).split("/")[0]


def merge_rows(kind: str, shipped: list[dict[str, Any]], new: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``shipped`` with every family of ``new`` (but the always-run baselines) replaced by ``new``'s rows, in
    place, and families ``shipped`` lacks appended.

    :raises ValueError: the two runs' ADRC+MPC episodes differ (not the same suite).
    """
    if kind == "episodes":

        def key(r: dict[str, Any]) -> tuple:
            return r["scenario"], r["seed"], r["return"]

        if {key(r) for r in new if r["family"] == BASELINE} != {key(r) for r in shipped if r["family"] == BASELINE}:
            raise ValueError(
                "the run to merge and the shipped benchmark differ in ADRC+MPC's episodes: not the same "
                "suite; run wmr-benchmark's default suite, or publish the whole run without --merge"
            )
    families = {_family(kind, r) for r in new} - set(ALWAYS_RUN)

    def slot(r: dict[str, Any]) -> tuple[str, Any]:  # a family's rows of one scenario (or statistics group)
        return _family(kind, r), r["group" if kind == "statistics" else "scenario"]

    by_slot: dict[tuple[str, Any], list[dict[str, Any]]] = defaultdict(list)
    for r in new:
        if _family(kind, r) in families:
            by_slot[slot(r)].append(r)
    out, done = [], set()
    for r in shipped:
        if _family(kind, r) not in families:
            out.append(r)
        elif slot(r) not in done:
            out += by_slot.get(slot(r), [])
            done.add(slot(r))
    out += [r for s, rows in by_slot.items() if s not in done for r in rows]
    return out


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def publish(source: str | Path, models_dir: str | Path = MODELS_DIR, merge: bool = False) -> list[Path]:
    """Copy a ``wmr-benchmark`` output directory's files into ``models_dir`` under their shipped names, with its
    figures; ``merge``: replace (or add) only the run's families in the shipped files, keeping the others (for a
    run of some families on the default suite)."""
    src, dest = Path(source), Path(models_dir)
    copied = []
    for kind, (_, shipped) in FILES.items():
        if merge:
            rows = merge_rows(kind, read_csv(find_file(dest, kind)), read_csv(find_file(src, kind)))
            _write_rows(dest / shipped, rows)
            copied.append(dest / shipped)
            continue
        copied.append(Path(shutil.copy2(find_file(src, kind), dest / shipped)))
    if merge:
        return copied  # the figures overlay every family: they stay the full run's
    if (src / "figures").is_dir():
        (dest / "figures").mkdir(exist_ok=True)
        for png in sorted((src / "figures").glob("*.png")):
            copied.append(Path(shutil.copy2(png, dest / "figures" / png.name)))
    return copied


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.report", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--from",
        dest="source",
        metavar="DIR",
        help="a wmr-benchmark output directory to publish into agents/models first (e.g. results/agents)",
    )
    p.add_argument(
        "--merge",
        action="store_true",
        help="with --from: replace only that run's families in the shipped files (a wmr-benchmark run of "
        "some families on the default suite), keeping the others",
    )
    p.add_argument("--models", default=str(MODELS_DIR), help="the shipped benchmark's directory (agents/models)")
    p.add_argument(
        "--readme", default=str(ROOT / "README.md"), help="the README whose include blocks are filled in ('' for none)"
    )
    p.add_argument("--reps", type=int, default=2000, help="bootstrap repetitions of the cost ratio's interval")
    args = p.parse_args(argv)
    if args.merge and not args.source:
        p.error("--merge needs --from DIR")
    written = publish(args.source, args.models, args.merge) if args.source else []
    written += write_report(args.models, args.reps) + update_model_cards(args.models)
    if args.readme and Path(args.readme).is_file():
        readme = Path(args.readme)
        readme.write_text(fill_includes(readme.read_text(), readme.parent))
        written.append(readme)
    for path in written:
        print(path)


if __name__ == "__main__":
    main()
