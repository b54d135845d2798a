"""Entry points of ``wmr-train``, ``wmr-benchmark`` and ``wmr-sweep`` that need no torch to start: on a core install
(``pip install wmrtrack``, without the ``agents`` extra) they say what to install instead of failing on an import.
"""

from __future__ import annotations

import importlib.util
import sys
from typing import Sequence

#: The modules the agents extra brings, and the install line that brings them.
AGENT_MODULES = ("torch", "stable_baselines3", "sb3_contrib", "rliable")
INSTALL = 'pip install "wmrtrack[agents]"   (from a clone: pip install -e ".[agents]")'


def missing_modules(modules: Sequence[str] = AGENT_MODULES) -> list[str]:
    """The modules of ``modules`` that cannot be imported here."""
    return [m for m in modules if importlib.util.find_spec(m) is None]


def require_agents(prog: str, modules: Sequence[str] = AGENT_MODULES) -> None:
    """Exit with a clear message (status 2) if the ``agents`` extra is not installed."""
    missing = missing_modules(modules)
    if missing:
        print(
            f"{prog}: needs the 'agents' extra ({', '.join(missing)} not installed). Install it with:\n"
            f"    {INSTALL}\n"
            "The core (wmr_gym, baselines, wmr-bench) runs without it.",
            file=sys.stderr,
        )
        raise SystemExit(2)


def train(argv: Sequence[str] | None = None) -> None:
    require_agents("wmr-train")
    from agents.train import main

    main(argv)


def benchmark(argv: Sequence[str] | None = None) -> None:
    require_agents("wmr-benchmark")
    from agents.benchmark import main

    main(argv)


def sweep(argv: Sequence[str] | None = None) -> None:
    require_agents("wmr-sweep")
    from agents.sweep import main

    main(argv)
