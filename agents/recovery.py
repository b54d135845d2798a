"""The hard conditions' goal table: at each severe level of the robustness suite, what share of the condition's cost
to ADRC+MPC each policy takes back, from the files the suite writes (no rollout is run again).

A policy *recovers half* of a condition at a level when its summed cost over the suite's episodes there is at most
``c_on - (c_on - c_off) / 2``: ``c_on`` ADRC+MPC's summed cost at that level, ``c_off`` its cost with the condition
off, on the same episodes. A learned family counts with its mean over seeds (its worst seed beside it); it must
also stay within :data:`NOMINAL_GOAL` of ADRC+MPC's cost on the RL benchmark's held-out random references (IQM
cost ratio over seeds x episodes, from ``benchmark-episodes.csv``). The goal beyond: below every model-based
reference under that level (the baselines, :data:`baselines.policies.BASELINES`, in the suite's files other than
ADRC+MPC and the feed-forward); every other policy is a learned one.

``python -m agents.recovery docs/figures/robustness-adrc-mpc-aware docs/figures/robustness-adrc-mpc-delay
docs/figures/robustness-dagger-mpc docs/figures/robustness-ppo-residual-aware docs/figures/robustness-dagger-mpc-aware
docs/figures/robustness-dagger-mpc-anchored-aware --figure docs/figures/recovery.png --out docs/tables/recovery.md``
reads each folder's ``robustness-episodes.csv``; the Hard conditions page (docs/hard-conditions.md) includes the
table and shows the figure (:func:`plot_recovery`).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.report import BASELINE, MODELS_DIR, cost_ratio_intervals, read_csv
from agents.suite import split_compensation
from baselines.policies import BASELINES

#: The severe levels the goal is set at: (condition, level index) of :func:`agents.robustness.make_conditions`.
SEVERE_LEVELS = (("pose_noise", 3), ("torque_limit", 3), ("delay", 3), ("realistic", 1))
#: The largest held-out nominal IQM cost ratio a family may have while it recovers a condition.
NOMINAL_GOAL = 1.01
FEEDFORWARD = "feedforward"
PAPER_SCENARIOS = {"circle", "double_lane_change", "parallel_parking", "regulation"}


def _family(policy: str) -> str:
    return policy.split("/")[0]


def _summed_costs(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str, int], dict[tuple[str, Any], float]]:
    """``(policy, condition, level index) -> {(scenario, seed): cost}``."""
    out: dict[tuple[str, str, int], dict[tuple[str, Any], float]] = defaultdict(dict)
    for r in rows:
        out[(str(r["policy"]), str(r["condition"]), int(r["level_index"]))][(str(r["scenario"]), r["seed"])] = float(
            r["cost"]
        )
    return out


def read_suites(folders: Sequence[str | Path]) -> list[dict[str, Any]]:
    """Every episode row of the suites' ``robustness-episodes.csv`` files, ADRC+MPC's and the feed-forward's kept
    once (each suite runs them on the same episodes).

    :param folders: directories written by ``python -m agents.robustness``.

    :raises FileNotFoundError: a folder without the file, naming it.
    """
    rows: list[dict[str, Any]] = []
    seen: set[str] = set()
    for folder in folders:
        path = Path(folder) / "robustness-episodes.csv"
        if not path.is_file():
            raise FileNotFoundError(f"{str(path)!r} not found: pass folders written by python -m agents.robustness")
        here = read_csv(path)
        policies = {str(r["policy"]) for r in here}
        rows += [r for r in here if str(r["policy"]) not in seen]
        seen |= policies
    return rows


def nominal_ratios(benchmark_episodes: str | Path | None) -> dict[str, tuple[float, float, float]]:
    """Per family, the held-out random references' IQM cost ratio [95 % CI] of a ``wmr-benchmark`` run.

    :param benchmark_episodes: its episodes file (``benchmark-episodes.csv`` or ``episodes.csv``); None: none.
    :raises FileNotFoundError: a file that does not exist, naming it.
    """
    if benchmark_episodes is None:
        return {}
    if not Path(benchmark_episodes).is_file():
        raise FileNotFoundError(
            f"{str(benchmark_episodes)!r} not found: pass --benchmark a wmr-benchmark episodes file, or --no-benchmark"
        )
    episodes = read_csv(benchmark_episodes)
    held_out = {str(e["scenario"]) for e in episodes} - PAPER_SCENARIOS
    return cost_ratio_intervals(episodes, held_out)


def recovery_rows(
    rows: Sequence[dict[str, Any]], nominal: dict[str, tuple[float, float, float]]
) -> list[dict[str, Any]]:
    """One row per severe level and policy family: its summed cost, the share it recovers, the goals.

    :param rows: the suites' episode rows (:func:`read_suites`).
    :param nominal: per learned family, its held-out nominal IQM cost ratio [CI] (:func:`nominal_ratios`).
    :raises ValueError: a policy that ran other episodes than ADRC+MPC at a level.
    """
    costs = _summed_costs(rows)
    families: dict[str, list[str]] = defaultdict(list)
    for policy in sorted({p for p, _, _ in costs}):
        if policy not in (BASELINE, FEEDFORWARD):
            families[_family(policy)].append(policy)
    out = []
    for condition, level in SEVERE_LEVELS:
        on_episodes = costs.get((BASELINE, condition, level))
        off_episodes = costs.get((BASELINE, condition, 0))
        if not on_episodes or not off_episodes:
            continue
        on, off = sum(on_episodes.values()), sum(off_episodes.values())
        line = on - 0.5 * (on - off)
        level_name = next(str(r["level"]) for r in rows if r["condition"] == condition and r["level_index"] == level)
        per_family: dict[str, list[float]] = {}
        for family, policies in families.items():
            sums = []
            for policy in policies:
                episodes = costs.get((policy, condition, level))
                if episodes is None:
                    continue
                if set(episodes) != set(on_episodes):
                    raise ValueError(f"{policy} ran other episodes than {BASELINE} under {condition} {level_name}")
                sums.append(sum(episodes.values()))
            if sums:
                per_family[family] = sums
        references = {f: s[0] for f, s in per_family.items() if f in BASELINES}
        best_reference = min(references.values(), default=math.nan)
        for family, sums in per_family.items():
            cost = float(np.mean(sums))
            learned = family not in references
            # A family inside the aware compensations is its agents' own with every condition off (each layer is
            # the identity there), so its nominal check is theirs.
            point = nominal.get(split_compensation(family)[0], (math.nan,) * 3)[0] if learned else math.nan
            out.append(
                {
                    "condition": condition,
                    "level": level_name,
                    "episodes": len(on_episodes),
                    "family": family,
                    "learned": learned,
                    "seeds": len(sums),
                    "cost": cost,
                    "worst_seed": float(max(sums)),
                    "best_seed": float(min(sums)),
                    "adrc_mpc_off": off,
                    "adrc_mpc_on": on,
                    "half_line": line,
                    "recovered": (on - cost) / (on - off) if on != off else math.nan,
                    "half": cost <= line,
                    "nominal": point,
                    "beyond": cost < best_reference if learned else None,
                }
            )
    return out


def recovery_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The table of :func:`recovery_rows`: costs are sums over the level's episodes."""
    lines = [
        "Summed cost over the suite's episodes at each severe level (their number in the level's column). Half line: "
        "ADRC+MPC's cost there minus half "
        "of what the condition costs it (its cost there less its cost with the condition off). A learned family's "
        "cost is its mean over seeds; nominal: its held-out random IQM cost ratio in the RL benchmark (goal "
        f"<= {NOMINAL_GOAL}); beyond: below every model-based reference at that level.",
        "",
        "| level | policy | seeds | summed cost (worst seed) | ADRC+MPC off -> on | half line | recovered | "
        "half recovered | nominal | beyond |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cost = f"{r['cost']:.3f}" + (f" ({r['worst_seed']:.3f})" if r["seeds"] > 1 else "")
        recovered = f"{100 * r['recovered']:.0f} %" if math.isfinite(r["recovered"]) else "n/a"
        if not r["learned"]:
            half, nominal, beyond = ("yes" if r["half"] else "no") + " (reference)", "", ""
        else:
            nominal_ok = math.isfinite(r["nominal"]) and r["nominal"] <= NOMINAL_GOAL
            half = "yes" if r["half"] and nominal_ok else "no"
            nominal = f"{r['nominal']:.4f} ({'yes' if nominal_ok else 'no'})" if math.isfinite(r["nominal"]) else "n/a"
            beyond = "yes" if r["beyond"] else "no"
        where = r["condition"] if r["level"] == r["condition"] else f"{r['condition']} {r['level']}"
        where += f" ({r['episodes']} episodes)"
        lines.append(
            f"| {where} | `{r['family']}` | {r['seeds']} | {cost} | "
            f"{r['adrc_mpc_off']:.3f} -> {r['adrc_mpc_on']:.3f} | {r['half_line']:.3f} | {recovered} | {half} | "
            f"{nominal} | {beyond} |"
        )
    return "\n".join(lines) + "\n"


def plot_recovery(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """The goal table as a figure: one panel per severe level, a bar per policy of the share of the condition's cost
    it takes back (a learned family's mean over seeds, a line across its seeds' range), the goal's 50 % and the best
    model-based reference's share as vertical lines.

    :param rows: :func:`recovery_rows`'s.
    :param path: the PNG to write.
    :returns: ``path``.
    :raises ValueError: no rows (no severe level in the suites' files).
    """
    from agents.robustness import _pyplot

    if not rows:
        raise ValueError("no severe level in the suites' files to draw: pass folders that ran the severe levels")
    plt = _pyplot()
    levels = list(dict.fromkeys((r["condition"], r["level"]) for r in rows))
    cols = min(2, len(levels))
    nrows = math.ceil(len(levels) / cols)
    families = list(dict.fromkeys(r["family"] for r in rows))
    fig, axes = plt.subplots(
        nrows, cols, figsize=(6.4 * cols, 0.32 * len(families) * nrows + 1.2 * nrows), squeeze=False
    )
    for ax, (condition, level) in zip(axes.flat, levels):
        here = [r for r in rows if (r["condition"], r["level"]) == (condition, level)]
        span = here[0]["adrc_mpc_on"] - here[0]["adrc_mpc_off"]
        share = [100 * r["recovered"] for r in here]
        y = np.arange(len(here))
        ax.barh(y, share, color=["tab:blue" if r["learned"] else "tab:gray" for r in here], height=0.6)
        for k, r in enumerate(here):
            if r["seeds"] > 1 and span != 0:  # a condition that costs nothing has no share to take back (n/a)
                # A higher cost is a smaller share, so the worst seed is the range's low end.
                low, high = (100 * (r["adrc_mpc_on"] - r[seed]) / span for seed in ("worst_seed", "best_seed"))
                ax.plot([low, high], [k, k], color="black", linewidth=1)
        ax.axvline(50, color="tab:red", linestyle="--", linewidth=1, label="the goal: half")
        references = [100 * r["recovered"] for r in here if not r["learned"]]
        if references:
            ax.axvline(max(references), color="tab:gray", linestyle=":", linewidth=1, label="best reference")
        ax.set_yticks(y, [f"{r['family']} ({r['seeds']})" if r["learned"] else r["family"] for r in here], fontsize=7)
        ax.invert_yaxis()
        where = condition if level == condition else f"{condition} {level}"
        ax.set_title(f"{where}: ADRC+MPC {here[0]['adrc_mpc_off']:.3f} -> {here[0]['adrc_mpc_on']:.3f}", fontsize=9)
        ax.set_xlabel("share of the condition's cost taken back [%] (seeds' range)", fontsize=8)
        ax.grid(True, axis="x", alpha=0.3)
    for ax in list(axes.flat)[len(levels) :]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8)
    fig.suptitle("Severe levels: what each policy takes back of what the condition costs ADRC+MPC (grey: references)")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agents.recovery", description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", help="folders written by python -m agents.robustness")
    parser.add_argument(
        "--benchmark",
        default=str(MODELS_DIR / "benchmark-episodes.csv"),
        help="a wmr-benchmark episodes file, for the learned families' nominal cost ratio",
    )
    parser.add_argument("--no-benchmark", action="store_true", help="leave the nominal cost ratio out")
    parser.add_argument("--out", help="write the table here (default: print it)")
    parser.add_argument("--figure", help="also draw the table as a figure, a PNG written here")
    args = parser.parse_args(argv)
    try:
        rows = recovery_rows(read_suites(args.folders), nominal_ratios(None if args.no_benchmark else args.benchmark))
    except (FileNotFoundError, ValueError) as exc:
        parser.error(str(exc))
    table = recovery_markdown(rows)
    if args.figure:
        try:
            figure = plot_recovery(rows, args.figure)
        except ValueError as exc:
            parser.error(str(exc))
        # stderr, so that without --out the table alone goes to stdout
        print(f"wrote {figure}", file=sys.stderr)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(table)
        print(f"wrote {args.out}")
    else:
        print(table, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
