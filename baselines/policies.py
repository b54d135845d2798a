"""The baseline policies by name: one registry for the reproduction, the residual agents' bases and the
benchmark."""

from __future__ import annotations

from typing import Any, Callable

from baselines.terminal_controller import TerminalControllerPolicy


def _adrc_mpc(env: Any, **kwargs: Any) -> Any:
    # Imported lazily: the MPC builds its NLP with CasADi; the terminal controller needs neither.
    from baselines.mpc import ADRCMPCPolicy

    return ADRCMPCPolicy.from_env(env, **kwargs)


#: ``name -> (factory(env, **kwargs), one-line description)``; kwargs go to the policy's ``from_env``.
BASELINES: dict[str, tuple[Callable[..., Any], str]] = {
    "adrc-mpc": (_adrc_mpc, "the paper's MPC (26)-(33) over the env's ADRC servo"),
    "terminal": (TerminalControllerPolicy.from_env, "the terminal controller (28) alone, projected onto the diamond"),
}


def make_baseline(name: str, env: Any, **kwargs: Any) -> Any:
    """Build the baseline ``name`` for ``env`` (wrapped or not).

    :param name: a key of :data:`BASELINES` (``"adrc-mpc"`` or ``"terminal"``).
    :param kwargs: passed to the policy's ``from_env`` (e.g. ``config=MPCConfig.paper()`` or ``solver="ipopt"``).
    :raises ValueError: an unknown name.
    """
    if name not in BASELINES:
        raise ValueError(f"baseline {name!r} is not known; valid choices: {list(BASELINES)}")
    return BASELINES[name][0](env, **kwargs)
