"""The documentation: the site builds strictly, the README's quickstart runs as written, every generated block is
what its source gives, and every table file a page includes is what its command writes (regenerated on a tiny
case, or from the command's own data files, and compared)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import require_or_skip

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
sys.path.insert(0, str(ROOT / "docs" / "_scripts"))
sys.path.insert(0, str(ROOT / "benchmarks"))

needs_agents = pytest.mark.skipif(
    importlib.util.find_spec("rliable") is None, reason="the agents extra is not installed (pip install -e '.[agents]')"
)


def _header_and_widths(text: str) -> tuple[str, set[int]]:
    """A markdown table's header line and the set of its rows' cell counts (the table's structure)."""
    rows = [line for line in text.splitlines() if line.startswith("|")]
    return rows[0], {line.count(" | ") + 1 for line in rows if not set(line) <= set("|-")}


# --- the site and the README -----------------------------------------------------------------------------------


def test_site_builds_strictly(tmp_path):
    """`mkdocs build --strict`: a broken link, a missing page or include, or a drifted environment table fails.
    Skipped where the docs extra is missing, except under `make test` (WMRTRACK_REQUIRE_EXTRAS=1), where it fails."""
    for module in ("mkdocs", "material", "mkdocstrings"):
        require_or_skip(module, "the docs extra is not installed (pip install -e '.[docs]'); make test installs it")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "MPLBACKEND": "Agg"}
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "environment" / "index.html").is_file()


def test_readme_is_a_front_door():
    text = README.read_text()
    assert len(text.splitlines()) <= 200 and len(text.encode()) <= 12 * 1024
    first_screen = "\n".join(text.splitlines()[:60])
    for needed in ("![", "pip install torch==2.13.0", "```python"):
        assert needed in first_screen, needed
    for needed in ("wmr-train ", "wmr-benchmark ", "make run", "make test", "## Citing", "## License"):
        assert needed in text, needed


def quickstart() -> str:
    """The README's first Python block under its Quickstart heading."""
    section = README.read_text().split("## Quickstart", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README.md has no python block under ## Quickstart"
    return match.group(1)


def test_readme_quickstart_runs_as_written(tmp_path):
    """The block as the README has it, in a fresh interpreter, without torch or SB3 imported."""
    script = tmp_path / "quickstart.py"
    script.write_text(
        quickstart() + "\nimport sys\nassert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules\n"
    )
    result = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert result.returncode == 0, result.stderr
    assert re.search(r"return -\d+\.\d+, SSE x_e \d", result.stdout), result.stdout


def test_readme_links_exist():
    for target in re.findall(r"\]\(((?:docs|agents)/[^)#]+|[A-Z]+\.(?:md|cff)|LICENSE)", README.read_text()):
        assert (ROOT / target).exists(), target


def test_generated_blocks_are_in_sync():
    """README.md and every page hold what their blocks' sources give now (`python docs/_scripts/blocks.py`)."""
    import blocks

    stale = [str(p.relative_to(ROOT)) for p in blocks.sources() if blocks.fill(p.read_text()) != p.read_text()]
    assert not stale, f"stale generated blocks in {stale}: run `python docs/_scripts/blocks.py`"


def test_env_tables_cover_envconfig():
    """Every argument of EnvConfig is in the generated tables with its default, and every info key a step reports."""
    import dataclasses

    import gen_env

    from wmr_gym.rules import EnvConfig

    text = gen_env.env_arguments() + gen_env.env_robustness()
    for field in dataclasses.fields(EnvConfig):
        assert f"| `{field.name}` |" in text, field.name
    info = gen_env.env_info()
    for key in gen_env._info_of_a_step():
        assert f"| `{key}` |" in info, key


def test_env_tables_fail_on_drift():
    import gen_env

    doc = gen_env.docstring_sections()
    doc["Arguments"] = doc["Arguments"].replace("``max_tracking_error``", "``max_error``")
    original = gen_env.docstring_sections
    gen_env.docstring_sections = lambda d=None: doc
    try:
        with pytest.raises(ValueError, match="disagree"):
            gen_env.env_arguments()
    finally:
        gen_env.docstring_sections = original


def test_no_history_talk():
    """The repository speaks of the software, not of its making (CHANGELOG.md and the model cards hold history),
    and the shipped agents' config.json files name no local path."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    pattern = re.compile(
        r"\bsessions?\b|\bissue \d|\bissue.s\b|\btoday\b|this (\d-core )?machine|fast state|slow state"
        r"|former default",
        re.I,
    )
    # A shipped agent's config.json names no machine's directory: no absolute path, no local runs/ directory.
    local_path = re.compile(r'"/|(?<![\w-])runs/')
    hits = []
    for name in files:
        path = ROOT / name
        if name.startswith("agents/models/") and name.endswith("/config.json") and path.is_file():
            hits += [
                f"{name}:{n}: {line.strip()[:100]}"
                for n, line in enumerate(path.read_text().splitlines(), 1)
                if local_path.search(line)
            ]
            continue
        if path.suffix not in (".py", ".md", ".toml", ".yml", ".yaml", ".cff", ".txt", "") or not path.is_file():
            continue
        if name.startswith("agents/models/") and path.suffix != ".md":
            continue
        for n, line in enumerate(path.read_text(errors="ignore").splitlines(), 1):
            if pattern.search(line) and name != "tests/test_docs.py":
                hits.append(f"{name}:{n}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


# --- every table file is what its command writes ---------------------------------------------------------------


@needs_agents
def test_headline_and_benchmark_report_are_what_the_report_writes(tmp_path):
    """A tiny wmr-benchmark run (the baselines on two 1 s scenarios) through agents.report gives the committed
    files' structure; the committed files are what agents.report writes from the committed benchmark files."""
    from agents import report
    from agents.benchmark import named_suite, run_benchmark

    run_benchmark(
        ["adrc-mpc", "terminal"],
        named_suite("tiny", 1.0, [20000, 20001]),
        tmp_path,
        figures=False,
        backend="serial",
        reps=50,
    )
    report.write_report(tmp_path, reps=50)
    models = ROOT / "agents" / "models"
    for name in ("headline.md", "statistics.md"):
        ours = _header_and_widths((tmp_path / name).read_text())
        shipped = _header_and_widths((models / name).read_text())
        assert ours == shipped, name
    assert _header_and_widths((tmp_path / "headline.md").read_text())[0] == report.HEADLINE_HEADER
    ours = _header_and_widths((tmp_path / "scores.md").read_text())  # one column per scenario of the suite
    assert ours[0].startswith("| policy | circle |") and len(ours[1]) == 1
    headings = [line for line in (tmp_path / "BENCHMARK.md").read_text().splitlines() if line.startswith("#")]
    assert headings == [line for line in (models / "BENCHMARK.md").read_text().splitlines() if line.startswith("#")]

    # The committed tables regenerate from the committed files exactly (the README's block is headline.md).
    copy = tmp_path / "models"
    copy.mkdir()
    for _, shipped in report.FILES.values():
        (copy / shipped).write_bytes((models / shipped).read_bytes())
    (copy / "figures").symlink_to(models / "figures")
    report.write_report(copy)
    for name in ("headline.md", "scores.md", "statistics.md", "training.md", "BENCHMARK.md"):
        assert (copy / name).read_text() == (models / name).read_text(), (
            f"agents/models/{name} is stale: run `python -m agents.report`"
        )


@needs_agents
def test_every_shipped_family_is_in_the_headline():
    from agents.benchmark import shipped_models

    headline = (ROOT / "agents" / "models" / "headline.md").read_text()
    for family in shipped_models():
        assert f"| `{family.name}` |" in headline, f"{family.name}: run wmr-benchmark and python -m agents.report"


@needs_agents
def test_model_cards_hold_their_scores():
    from agents import report

    models = ROOT / "agents" / "models"
    statistics = report.read_csv(models / "statistics.csv")
    episodes = report.read_csv(models / "benchmark-episodes.csv")
    for card in sorted(models.glob("*/README.md")):
        text = card.read_text()
        for section in ("## Config", "## Training", "## Held-out scores", "## Version history"):
            assert section in text, f"{card}: {section}"
        block = re.search(r"<!-- scores:start -->\n(.*?)<!-- scores:end -->", text, re.S)
        assert block and block.group(1) == report.model_card_scores(card.parent.name, statistics, episodes), (
            f"{card}: scores are stale, run `python -m agents.report`"
        )


def test_paper_metrics_are_what_wmr_bench_writes(tmp_path):
    """wmr-bench on one scenario (the cheap terminal controller) writes the committed table's header and columns."""
    from baselines.reproduce import run

    run(["regulation"], ["terminal"], tmp_path, progress=False, figures=False)
    ours = _header_and_widths((tmp_path / "metrics.md").read_text())
    shipped = _header_and_widths((ROOT / "docs" / "paper" / "metrics.md").read_text())
    assert ours[0] == shipped[0] and ours[1] <= shipped[1]


@needs_agents
def test_robustness_tables_are_what_the_suite_writes():
    """robustness.md is what agents.robustness writes from its own robustness.csv (its --redraw path), and
    robustness-statistics.md what it writes from robustness-statistics.csv."""
    from agents import report, robustness

    for folder in sorted((ROOT / "docs" / "figures").glob("robustness*")):
        rows = robustness.read_rows(folder / "robustness.csv")
        present = {r["condition"] for r in rows}
        conditions = [c for c in robustness.make_conditions() if c.name in present]
        assert robustness.markdown(rows, conditions) == (folder / "robustness.md").read_text(), folder
        if (folder / "robustness-statistics.csv").is_file():
            table = report.read_csv(folder / "robustness-statistics.csv")
            for row in table:
                row["unscaled_episodes"] = row.get("unscaled_episodes") or ""
            import tempfile

            with tempfile.TemporaryDirectory() as tmp:
                robustness.write_statistics(tmp, table)
                assert (
                    Path(tmp, "robustness-statistics.md").read_text()
                    == (folder / "robustness-statistics.md").read_text()
                ), folder


def test_speed_table_is_what_make_bench_writes(tmp_path):
    """speed_table.py on a tiny case: the committed table's header lines and columns, every workload named."""
    import speed_table

    items = speed_table.workloads(tiny=True)[:2]
    text = speed_table.markdown(items, speed_table.measure(items, rounds=1), "python benchmarks/speed_table.py", 1)
    shipped = (ROOT / "docs" / "tables" / "speed.md").read_text()
    for prefix in ("Machine: ", "Commit: ", "Command: `"):
        assert any(line.startswith(prefix) for line in shipped.splitlines()), prefix
        assert any(line.startswith(prefix) for line in text.splitlines()), prefix
    assert _header_and_widths(text)[0] == _header_and_widths(shipped)[0] == speed_table.HEADER
    names = {line.split(" | ")[0][2:] for line in shipped.splitlines() if line.startswith("| ")}
    assert {w.name for w in speed_table.workloads(tiny=False)} <= names | {speed_table.HEADER.split(" | ")[0][2:]}, (
        "docs/tables/speed.md lacks a workload: run `make bench`"
    )


def test_mpc_tables_writers():
    """mpc_solve_time's markdown writers give the structure the Baseline page includes (where measured)."""
    import mpc_solve_time

    optimality = mpc_solve_time.optimality_markdown(
        {"default": ([3e-4, 1e-4, -6e-4], 0.3)}, {"circle": 2.45, "parallel_parking": 0.27, "regulation": 1.65}
    )
    breakdown = mpc_solve_time.breakdown_markdown({"default": {"predict": 240.0, "QP": 190.0}})
    for text, name in ((optimality, "mpc-optimality.md"), (breakdown, "mpc-breakdown.md")):
        shipped = (ROOT / "docs" / "tables" / name).read_text()
        if shipped.startswith("Not measured"):
            continue
        assert _header_and_widths(text)[0].split(" | ")[0] == _header_and_widths(shipped)[0].split(" | ")[0], name


@needs_agents
def test_report_merge_adds_a_family_and_keeps_the_others(tmp_path):
    """`python -m agents.report --from DIR --merge`: a run of some families on the default suite replaces (or adds)
    only those in the shipped files; re-merging a shipped family's own rows changes nothing."""
    from agents import report

    models, run = tmp_path / "models", tmp_path / "run"
    models.mkdir()
    run.mkdir()
    shipped = {}
    for kind, (name, shipped_name) in report.FILES.items():
        (models / shipped_name).write_bytes((ROOT / "agents" / "models" / shipped_name).read_bytes())
        rows = report.read_csv(models / shipped_name)
        shipped[kind] = rows
        ours = []
        for r in rows:
            family = report._family(kind, r)
            if family in ("adrc-mpc", "feedforward", "ppo-residual-mpc"):
                ours.append(dict(r))
            if family == "ppo-residual-mpc-dr":  # a "new" family: the same numbers under another name
                copy = dict(r)
                for field in ("family", "policy"):
                    if field in copy:
                        copy[field] = str(copy[field]).replace("ppo-residual-mpc-dr", "new-family")
                ours.append(copy)
        report._write_rows(run / name, ours)
    report.publish(run, models, merge=True)
    for kind, (_, shipped_name) in report.FILES.items():
        merged = report.read_csv(models / shipped_name)
        assert merged[: len(shipped[kind])] == shipped[kind], kind  # the others kept, in place
        assert {report._family(kind, r) for r in merged[len(shipped[kind]) :]} == {"new-family"}, kind
    report.write_report(models, reps=50)
    assert "| `new-family` | 5 |" in (models / "headline.md").read_text()
    other = [r for r in report.read_csv(models / "benchmark-episodes.csv") if r["family"] == "adrc-mpc"]
    other[0]["return"] = -1.0
    report._write_rows(run / "episodes.csv", other)
    with pytest.raises(ValueError, match="not the same suite"):
        report.merge_rows("episodes", report.read_csv(models / "benchmark-episodes.csv"), other)
