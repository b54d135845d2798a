"""The hard conditions' goal table (agents.recovery) on hand-made suite files."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from agents.recovery import main, read_suites, recovery_markdown, recovery_rows

FIELDS = ["condition", "level", "level_index", "policy", "scenario", "seed", "cost"]


def write_suite(folder: Path, costs: dict[tuple[str, int], dict[str, float]]) -> Path:
    """``{(policy, level index): {scenario: cost}}`` under torque_limit (level 0 none, 3 at 2 N m)."""
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "robustness-episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        for (policy, level), episodes in costs.items():
            for scenario, cost in episodes.items():
                name = "none" if level == 0 else "2 N m"
                w.writerow(dict(zip(FIELDS, ["torque_limit", name, level, policy, scenario, 0, cost])))
    return folder


def test_half_recovery_is_measured_against_adrc_mpc_on_the_same_episodes(tmp_path: Path) -> None:
    base = {("adrc-mpc", 0): {"circle": 1.0, "parking": 1.0}, ("adrc-mpc", 3): {"circle": 3.0, "parking": 3.0}}
    reference = write_suite(
        tmp_path / "ref",
        {
            **base,
            ("adrc-mpc-aware", 0): {"circle": 1.0, "parking": 1.0},
            ("adrc-mpc-aware", 3): {"circle": 1.5, "parking": 1.5},
        },
    )
    # c_off = 2, c_on = 6: the half line is 4. Seed 0 costs 3.8, seed 1 4.4: the mean 4.1 misses it.
    learned = write_suite(
        tmp_path / "learned",
        {
            **base,
            ("student/seed0", 3): {"circle": 1.9, "parking": 1.9},
            ("student/seed1", 3): {"circle": 2.2, "parking": 2.2},
        },
    )
    rows = {r["family"]: r for r in recovery_rows(read_suites([reference, learned]), {"student": (1.004, 1.0, 1.01)})}
    assert rows["adrc-mpc-aware"]["half"] and not rows["adrc-mpc-aware"]["learned"]
    student = rows["student"]
    assert student["half_line"] == pytest.approx(4.0) and student["cost"] == pytest.approx(4.1)
    assert student["worst_seed"] == pytest.approx(4.4) and student["recovered"] == pytest.approx(0.475)
    assert not student["half"] and student["beyond"] is False
    assert "| torque_limit 2 N m (2 episodes) | `student` | 2 | 4.100 (4.400) |" in recovery_markdown(
        list(rows.values())
    )


def test_a_family_inside_the_aware_compensations_takes_its_agents_nominal_check(tmp_path: Path) -> None:
    suite = write_suite(
        tmp_path / "composed",
        {
            ("adrc-mpc", 0): {"circle": 1.0},
            ("adrc-mpc", 3): {"circle": 3.0},
            ("student+aware/seed0", 3): {"circle": 1.5},
        },
    )
    [row] = [r for r in recovery_rows(read_suites([suite]), {"student": (1.004, 1.0, 1.01)}) if r["learned"]]
    assert row["family"] == "student+aware" and row["nominal"] == 1.004 and row["half"]


def test_a_family_on_other_episodes_or_a_missing_file_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    base = {("adrc-mpc", 0): {"circle": 1.0}, ("adrc-mpc", 3): {"circle": 3.0}}
    odd = write_suite(tmp_path / "odd", {**base, ("student/seed0", 3): {"regulation": 1.0}})
    with pytest.raises(SystemExit):
        main([str(odd), "--no-benchmark"])
    assert "ran other episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(odd), "--benchmark", str(tmp_path / "none.csv")])
    assert "none.csv" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tmp_path / "absent")])
    assert "robustness-episodes.csv" in capsys.readouterr().err


def test_the_published_table_is_what_its_command_writes(tmp_path: Path) -> None:
    """The Hard conditions page's `python -m agents.recovery ...` command, run again, writes the table it includes."""
    import re
    import shlex

    root = Path(__file__).resolve().parents[1]
    page = (root / "docs" / "hard-conditions.md").read_text()
    command = re.search(r"`python -m agents\.recovery ([^`]+)`", page)
    assert command, "the Hard conditions page names the command that writes docs/tables/recovery.md"
    args = shlex.split(command.group(1))
    assert args[-4:] == ["--figure", "docs/figures/recovery.png", "--out", "docs/tables/recovery.md"]
    assert "figures/recovery.png" in page, "the page shows the figure its command draws"
    out, figure = tmp_path / "recovery.md", tmp_path / "recovery.png"
    main([*(str(root / a) for a in args[:-4]), "--figure", str(figure), "--out", str(out)])
    assert out.read_text() == (root / "docs" / "tables" / "recovery.md").read_text()
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_figure_draws_every_level_and_refuses_nothing_to_draw(tmp_path: Path, capsys) -> None:
    from agents.recovery import plot_recovery

    # The condition costs ADRC+MPC nothing here (on == off): no share to take back, and still a figure.
    free = {("adrc-mpc", 0): {"circle": 1.0}, ("adrc-mpc", 3): {"circle": 1.0}}
    folder = write_suite(tmp_path / "free", {**free, ("s/seed0", 3): {"circle": 0.9}, ("s/seed1", 3): {"circle": 1.2}})
    rows = recovery_rows(read_suites([folder]), {})
    assert {r["family"]: r["best_seed"] for r in rows}["s"] == pytest.approx(0.9)
    figure = plot_recovery(rows, tmp_path / "out" / "recovery.png")
    assert figure.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="severe level"):
        plot_recovery([], tmp_path / "none.png")
    assert main([str(folder), "--no-benchmark", "--figure", str(tmp_path / "cli.png")]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("Summed cost") and "cli.png" in err and (tmp_path / "cli.png").is_file()
