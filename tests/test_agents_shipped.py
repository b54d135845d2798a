"""The shipped agents: every seed of every family reloads and reproduces the returns recorded when it was shipped,
and the families are the ones the README reports."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
from agents.benchmark import MODELS_DIR, shipped_models  # noqa: E402
from agents.ship import CHECK_EPISODES, record_checks  # noqa: E402

RUNS = sorted(p.parent for p in MODELS_DIR.glob("*/*/recorded.json"))


def test_the_shipped_families_have_five_seeds_or_more() -> None:
    families = {p.name: sorted(d.name for d in p.iterdir() if (d / "config.json").is_file()) for p in shipped_models()}
    for name in ("ppo-residual-mpc", "ppo-residual-terminal", "ppo-command"):
        assert len(families.get(name, [])) >= 5, (name, families.get(name))


@pytest.mark.parametrize("run", RUNS, ids=[f"{p.parent.name}/{p.name}" for p in RUNS])
def test_a_shipped_agent_reproduces_its_recorded_returns(run: Path) -> None:
    recorded = json.loads((run / "recorded.json").read_text())
    assert set(recorded) == {label for label, _, _ in CHECK_EPISODES}
    got = record_checks(run)
    for label, value in recorded.items():
        assert got[label] == pytest.approx(value, rel=1e-6, abs=1e-9), label
    config = json.loads((run / "config.json").read_text())
    assert config["training"]["timesteps"] > 0 and config["training"]["wall_time_s"] > 0
    assert (run / "eval" / "evaluations.npz").is_file() and (run / "tensorboard.json").is_file()
