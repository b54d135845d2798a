"""Copy a trained run's model into ``agents/models/<name>/``: only what loading and the benchmark need.

``python -m agents.ship runs/ppo-residual ppo-residual-mpc`` writes ``model.zip``, ``vecnormalize.pkl``,
``config.json`` and ``eval/evaluations.npz`` (the learning curve), a few hundred kB in all.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Sequence

from agents.benchmark import MODELS_DIR
from agents.saved import WHICH, _model_files


def ship_run(run_dir: str | Path, name: str, which: str = "best", models_dir: str | Path = MODELS_DIR) -> Path:
    """Copy the ``which`` model of ``run_dir`` (with its statistics, config and learning curve) to
    ``models_dir/name``.

    :raises ValueError: ``run_dir`` is not a finished run.
    """
    run = Path(run_dir)
    model, stats = _model_files(run, which)
    if not (run / "config.json").is_file():
        raise ValueError(f"{str(run)!r} has no config.json; ship a directory written by wmr-train")
    dest = Path(models_dir) / name
    (dest / "eval").mkdir(parents=True, exist_ok=True)
    shutil.copy2(model, dest / "model.zip")
    if stats.is_file():
        shutil.copy2(stats, dest / "vecnormalize.pkl")
    config = json.loads((run / "config.json").read_text())
    config["shipped_from"] = {"run": str(run), "model": model.name}
    (dest / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    curve = run / "eval" / "evaluations.npz"
    if curve.is_file():
        shutil.copy2(curve, dest / "eval" / "evaluations.npz")
    return dest


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agents.ship", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="a run directory written by wmr-train")
    p.add_argument("name", help="the model's directory name under agents/models")
    p.add_argument("--which", choices=WHICH, default="best", help="best (EvalCallback's) or final model")
    args = p.parse_args(argv)
    try:
        print(ship_run(args.run_dir, args.name, args.which))
    except ValueError as exc:
        p.error(str(exc))


if __name__ == "__main__":
    main()
