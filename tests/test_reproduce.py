"""wmr-bench, the main job: figures, tables and the paper's SSE beside ours."""

import csv

import pytest

from baselines.reproduce import main, run


def test_wmr_bench_writes_figures_and_tables(tmp_path, capsys):
    main(
        [
            "--scenarios",
            "double_lane_change",
            "regulation",
            "--policies",
            "terminal",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    table = (tmp_path / "metrics.md").read_text()
    assert "| terminal | double_lane_change |" in table and "| terminal | regulation |" in table
    assert "| paper (ADRC+MPC) | 0.0026 | 0.0051 | 0.0019 |" in table
    assert "| ours: terminal |" in table
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    columns = {"sse_x_e", "rmse_theta_e", "fallbacks", "compute_ms_p99", "real_time_factor"}
    assert len(rows) == 2 and columns <= set(rows[0])
    assert float(rows[0]["max_constraint_value"]) <= 1.0 + 1e-9
    for name in ("double_lane_change-terminal.png", "regulation-terminal.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 10_000
    assert "figures and tables in" in capsys.readouterr().out


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"scenarios": ["moon"]}, "scenario 'moon' is not known; valid choices"),
        ({"policies": ["pid"]}, "policy 'pid' is not known; valid choices"),
        ({"grid": "fine"}, "grid='fine' is not known; valid choices"),
    ],
)
def test_bad_arguments_name_the_valid_choices(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        run(out_dir=tmp_path, progress=False, **kwargs)
