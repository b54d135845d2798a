import importlib
import os
from types import ModuleType

import pytest

# Headless plotting everywhere in the tests; torch on one thread so two pytest workers share 2 cores well.
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")

#: Set (to anything but "" or "0") by `make test`, which installs every extra: a test of an optional extra fails
#: where the extra is missing instead of skipping.
REQUIRE_EXTRAS = "WMRTRACK_REQUIRE_EXTRAS"


def extras_required() -> bool:
    """Whether :data:`REQUIRE_EXTRAS` makes the optional extras required."""
    return os.environ.get(REQUIRE_EXTRAS, "") not in ("", "0")


def require_or_skip(module: str, reason: str) -> ModuleType:
    """``module`` imported; where it cannot be, skip the test with ``reason``, or fail it where
    :data:`REQUIRE_EXTRAS` is set (`make test`, where no such test may be skipped)."""
    if not extras_required():
        return pytest.importorskip(module, reason=reason)
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        pytest.fail(
            f"{reason}, and {REQUIRE_EXTRAS}={os.environ[REQUIRE_EXTRAS]} (make test) requires it: {exc}", pytrace=False
        )
