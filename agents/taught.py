"""The taught policies' table: every learned family of a benchmark run measured against the goals of a policy
taught by ADRC+MPC, from the files ``wmr-benchmark`` writes (no rollout is run again).

``python -m agents.taught`` reads ``agents/models/benchmark-episodes.csv`` (or ``--from DIR``'s ``episodes.csv``)
and the families' ``config.json`` files, and writes ``agents/models/taught.md``, which the Distillation page
includes. Per family: the held-out random references' IQM cost ratio to ADRC+MPC over seeds x episodes with its
95 % stratified-bootstrap interval and the worst episode; the IQM over seeds of the cost ratio on the circle, the
parking and regulation; the lane change's largest sum of squared errors over seeds, per error component, beside
the paper's ADRC+MPC (5.2: 0.0026, 0.0051, 0.0019); terminations; compute per step as a ratio to ADRC+MPC's in the
same run (medians of the episodes' medians); labelled states or env steps, and wall time, per seed. A goal met is
marked ``yes``, one missed ``no``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.report import BASELINE, MODELS_DIR, cost_ratio_intervals, find_file, read_csv
from baselines.policies import BASELINES

#: The paper's ADRC+MPC on the double lane change (section 5.2): SSE of x_e, y_e, theta_e.
PAPER_LANE_CHANGE_SSE = (0.0026, 0.0051, 0.0019)
#: The goals of a taught policy: held-out random IQM cost ratio, each other paper scenario's, compute share.
GOALS = {"random": 1.005, "scenario": 1.01, "compute": 0.1, "states": 1_000_000, "core_minutes": 60.0}
OTHER_SCENARIOS = ("circle", "parallel_parking", "regulation")
LANE_CHANGE = "double_lane_change"
BASELINE_FAMILIES = tuple(BASELINES)


def _iqm(values: Sequence[float]) -> float:
    from agents.statistics import iqm

    return iqm(np.asarray(values, dtype=float)[:, None]) if len(values) else math.nan


def _mark(ok: bool) -> str:
    return "yes" if ok else "no"


def family_training(family: str, models_dir: Path) -> dict[str, Any]:
    """The family's largest labelled states (or env steps) and core-minutes per seed, from its ``config.json`` files
    (a training process runs on one core: torch and the teacher's batch on one thread each), and whether it was
    taught (``agents.distill``)."""
    states, walls, taught = [], [], False
    found = [d for d in (Path(models_dir, family), MODELS_DIR / family) if any(d.glob("*/config.json"))]
    for config_file in sorted(found[0].glob("*/config.json")) if found else []:
        config = json.loads(config_file.read_text())
        training = config.get("training", {})
        taught = taught or "distill" in config
        states.append(training.get("labelled_states", training.get("timesteps")) or 0)
        walls.append((training.get("wall_time_s") or 0) / 60)
    return {"states": max(states, default=None), "minutes": max(walls, default=None), "taught": taught}


def taught_rows(
    episodes: Sequence[dict[str, Any]], models_dir: Path = MODELS_DIR, reps: int = 2000
) -> list[dict[str, Any]]:
    """One row per learned family of the episodes (baselines left out, ADRC+MPC's own compute as the reference)."""
    paper = set(OTHER_SCENARIOS) | {LANE_CHANGE}
    held_out = {e["scenario"] for e in episodes} - paper  # the held-out random references' label
    intervals = cost_ratio_intervals(episodes, held_out, reps)
    by: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for e in episodes:
        by[e["family"]][e["scenario"]].append(e)
    base_compute = float(np.median([e["compute_ms_median"] for s in by[BASELINE].values() for e in s]))
    rows = []
    for family, scenarios in by.items():
        if family in BASELINE_FAMILIES:
            continue
        every = [e for s in scenarios.values() for e in s]
        lane = scenarios.get(LANE_CHANGE, [])
        sse = tuple(max((float(e[f"sse_{c}"]) for e in lane), default=math.nan) for c in ("x_e", "y_e", "theta_e"))
        training = family_training(family, models_dir)
        rows.append(
            {
                "family": family,
                "seeds": len({e["run"] for e in every}),
                "random": intervals.get(family, (math.nan,) * 3),
                "worst": max(
                    (float(e["cost_ratio"]) for s in held_out for e in scenarios.get(s, [])), default=math.nan
                ),
                "scenarios": {s: _iqm([float(e["cost_ratio"]) for e in scenarios.get(s, [])]) for s in OTHER_SCENARIOS},
                "lane_sse": sse,
                "terminations": int(sum(int(e["terminations"]) for e in every)),
                "compute": float(np.median([e["compute_ms_median"] for e in every])) / base_compute,
                **training,
            }
        )
    return rows


def _value(value: float, fmt: str, goal: bool | None = None, missing: str = "n/a: no such episode") -> str:
    if not math.isfinite(value):
        return missing
    return f"{value:{fmt}}" + ("" if goal is None else f" ({_mark(goal)})")


def taught_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The table of :func:`taught_rows`, each measured value beside whether it meets its goal."""
    head = (
        "| family | seeds | held-out random: IQM cost ratio [95 % CI] | below ADRC+MPC (interval under 1) | "
        "worst episode | circle | parking | regulation | lane change SSE x_e, y_e, theta_e (max over seeds) | "
        "terminations | compute / ADRC+MPC's | labelled states (taught) or env steps per seed | "
        "core-minutes per seed |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        point, low, high = r["random"]
        random = (
            f"{point:.4f} [{low:.4f}, {high:.4f}] ({_mark(point <= GOALS['random'])})"
            if math.isfinite(point)
            else "n/a: no such episode"
        )
        below = _mark(high < 1.0) if math.isfinite(high) else "n/a: no such episode"
        scenario = [_value(r["scenarios"][s], ".4f", r["scenarios"][s] <= GOALS["scenario"]) for s in OTHER_SCENARIOS]
        if all(math.isfinite(v) for v in r["lane_sse"]):
            sse_ok = all(v < p for v, p in zip(r["lane_sse"], PAPER_LANE_CHANGE_SSE))
            sse = ", ".join(f"{v:.2g}" for v in r["lane_sse"]) + f" ({_mark(sse_ok)})"
        else:
            sse = "n/a: no such episode"
        if r["states"] is None:
            states = minutes = "n/a: no config.json"
        elif r["taught"]:
            states = f"{r['states']:,} ({_mark(r['states'] <= GOALS['states'])})"
            minutes = f"{r['minutes']:.0f} ({_mark(r['minutes'] <= GOALS['core_minutes'])})"
        else:
            states, minutes = f"{r['states']:,}", f"{r['minutes']:.0f}"
        lines.append(
            f"| `{r['family']}` | {r['seeds']} | {random} | {below} | {_value(r['worst'], '.4f')} | "
            f"{' | '.join(scenario)} | {sse} | {r['terminations']} ({_mark(r['terminations'] == 0)}) | "
            f"{r['compute']:.3f} ({_mark(r['compute'] <= GOALS['compute'])}) | {states} | {minutes} |"
        )
    lines += [
        "",
        f"Goals of a policy taught by ADRC+MPC: the random references' IQM at or below "
        f"{GOALS['random']} (the interval says how sure that is), each of the circle, parking and regulation at "
        "or below "
        f"{GOALS['scenario']} (IQM over seeds), every lane-change SSE of every seed below the paper's ADRC+MPC "
        f"{PAPER_LANE_CHANGE_SSE}, no termination, at most {GOALS['compute']:g} of ADRC+MPC's compute per "
        f"step measured in the same run, at most {GOALS['states']:,} labelled states and "
        f"{GOALS['core_minutes']:.0f} core-minutes (30 minutes of 2 cores) per seed. RL from a taught policy "
        "aims to beat ADRC+MPC: the interval wholly under 1. The benchmark's episodes are held out: never used "
        "in training, model selection or tuning.",
    ]
    return "\n".join(lines) + "\n"


def write_taught(
    source: str | Path = MODELS_DIR,
    out: str | Path | None = None,
    models_dir: str | Path = MODELS_DIR,
    reps: int = 2000,
) -> Path:
    """Write ``taught.md`` from the benchmark files of ``source`` into ``out`` (default: ``source``)."""
    episodes = read_csv(find_file(source, "episodes"))
    path = Path(out or source) / "taught.md"
    path.write_text(
        "# Learned policies against the goals of a taught policy\n\n"
        + taught_markdown(taught_rows(episodes, Path(models_dir), reps))
    )
    return path


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.taught", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--from",
        dest="source",
        default=str(MODELS_DIR),
        help="a wmr-benchmark output directory or agents/models (default)",
    )
    p.add_argument("--out", help="where taught.md goes (default: the --from directory)")
    args = p.parse_args(argv)
    try:
        print(write_taught(args.source, args.out))
    except (FileNotFoundError, ValueError) as exc:
        p.error(str(exc))


if __name__ == "__main__":
    main()
