"""The environment page's tables, generated from the code: ``wmr_gym.rules.EnvConfig`` (every argument, its type
and default), ``WMRTrackEnv``'s docstring (what each means, its sections), the info of a real step, the
scenarios and the ceilings of ``wmr_gym.rules``.

Each generator returns markdown; :data:`GENERATORS` names them for the ``<!-- generate: NAME -->`` blocks that
``docs/_scripts/blocks.py`` fills (in the sources, and at build time through the mkdocs hook). A generator raises
when the docstring and the code disagree (an argument or an info key documented but not there, or there but not
documented), so the site cannot be built from a page that has drifted from the code.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Callable

#: The docstring sections rendered as they are (the tables among them are generated separately).
PROSE_SECTIONS = ("Description", "Action Space", "Rewards", "Starting State", "Episode End", "Version History")


def rst_to_markdown(text: str) -> str:
    """The docstrings' reST-isms as Markdown: ````x```` -> ```x```, ``:func:`~a.b``` -> ```b```,
    ``:class:`a.b``` -> ```a.b```, doctest lines as a Python block."""
    text = re.sub(
        r":(?:func|class|mod|meth|attr|data|obj):`~?([^`]+)`",
        lambda m: (
            "`" + (m.group(1).rsplit(".", 1)[-1] if m.group(0).split("`")[1].startswith("~") else m.group(1)) + "`"
        ),
        text,
    )
    text = re.sub(r"``([^`]+)``", r"`\1`", text)
    out, block = [], False
    for line in text.split("\n"):
        doctest = line.startswith(">>>") or line.startswith("...")
        if doctest and not block:
            out.append("```python")
            block = True
        elif block and not line.strip():
            out.append("```")
            block = False
        out.append(line)
    if block:
        out.append("```")
    return "\n".join(out)


def docstring_sections(doc: str | None = None) -> dict[str, str]:
    """``WMRTrackEnv``'s docstring split at its ``## `` headings (dedented, reST-isms kept)."""
    import inspect

    from wmr_gym.env import WMRTrackEnv

    text = inspect.cleandoc(doc if doc is not None else WMRTrackEnv.__doc__ or "")
    sections: dict[str, str] = {}
    name = None
    for line in text.split("\n"):
        if line.startswith("## "):
            name = line[3:].strip()
            sections[name] = ""
        elif name is not None:
            sections[name] += line + "\n"
    return {k: v.strip("\n") for k, v in sections.items()}


def parse_tables(text: str) -> list[list[list[str]]]:
    """The markdown tables of ``text``: a list of tables, each a list of rows of cells (header row first, the
    separator row dropped). Cells are split at `` | `` so a norm ``||x||`` in a cell stays whole."""
    tables, current = [], []
    for line in text.split("\n") + [""]:
        stripped = line.strip()
        if stripped.startswith("|") and stripped.endswith("|"):
            if not re.fullmatch(r"\|[\s:|-]+\|", stripped):  # not the separator row
                current.append([c.strip() for c in stripped[1:-1].strip().split(" | ")])
        elif current:
            tables.append(current)
            current = []
    return tables


def _cell(text: str) -> str:
    """A table cell safe for GitHub and Python-Markdown alike: the pipes of norms and absolute values as ``‖`` and
    ``∣`` (both split cells at a bare ``|``, GitHub even in code, and Python-Markdown shows an escaped one as
    ``\\|``)."""
    return rst_to_markdown(text).replace("||", "‖").replace("|", "∣")


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _meanings(section: str) -> dict[str, str]:
    """``argument -> meaning`` from the argument tables of a docstring section (a row may name several
    arguments, ``preview_steps``, ``preview_dt``)."""
    meanings = {}
    for table in parse_tables(section):
        for row in table[1:]:
            for name in re.findall(r"``(\w+)``", row[0]):
                meanings[name] = row[-1]
    return meanings


def _default(field: dataclasses.Field) -> str:
    if field.default is dataclasses.MISSING:
        return "required"
    value = field.default
    if value is None:
        return "None"
    return f"``{value!r}``" if isinstance(value, str) else f"``{value}``"


def _type(field: dataclasses.Field) -> str:
    return f"``{field.type}``" if isinstance(field.type, str) else f"``{getattr(field.type, '__name__', field.type)}``"


def _argument_rows(robustness: bool) -> list[list[str]]:
    from wmr_gym.rules import ROBUSTNESS_FIELDS, EnvConfig

    meanings = _meanings(docstring_sections()["Arguments"])
    fields = [f for f in dataclasses.fields(EnvConfig) if (f.name in ROBUSTNESS_FIELDS) == robustness]
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    missing = [f.name for f in fields if f.name not in meanings]
    stray = sorted(set(meanings) - names)
    if missing or stray:
        raise ValueError(
            f"WMRTrackEnv's Arguments tables and EnvConfig disagree: undocumented {missing}, "
            f"documented but not arguments {stray}"
        )
    return [[f"``{f.name}``", _type(f), _default(f), meanings[f.name]] for f in fields]


def env_arguments() -> str:
    """Every argument of ``WMRTrack-v0`` but the robustness conditions: its type and default from ``EnvConfig``,
    its meaning from the docstring."""
    return _table(["argument", "type", "default", "meaning"], _argument_rows(robustness=False))


def env_robustness() -> str:
    """The robustness conditions' arguments, with the value each takes in ``REALISTIC_CONDITIONS``."""
    from wmr_gym.rules import REALISTIC_CONDITIONS

    rows = _argument_rows(robustness=True)
    for row in rows:
        value = REALISTIC_CONDITIONS.get(row[0].strip("`"))
        if dataclasses.is_dataclass(value):
            value = ", ".join(
                f"{f.name}={getattr(value, f.name):g}"
                for f in dataclasses.fields(value)
                if getattr(value, f.name) != f.default
            )
        row.insert(3, "off" if value is None else f"``{value}``")
    return _table(["argument", "type", "default", "realistic mix", "meaning"], rows)


def env_observation() -> str:
    """The observation table of the docstring, checked against ``ObservationLayout`` of the default env."""
    from wmr_gym.observation import ObservationLayout
    from wmr_gym.rules import EnvConfig

    section = docstring_sections()["Observation Space"]
    table = parse_tables(section)[0]
    defaults = EnvConfig()
    layout = ObservationLayout(defaults.preview_steps, defaults.preview_dt)
    if len(layout.field_names()) != 8 + 2 * defaults.preview_steps:
        raise ValueError("the observation layout's fields do not match the docstring's 8 + 2 N entries")
    prose = [line for line in section.split("\n\n") if not line.lstrip().startswith("|") and ">>>" not in line]
    return (
        rst_to_markdown(prose[0])
        + "\n\n"
        + _table(table[0], table[1:])
        + "\n"
        + "".join(rst_to_markdown(p) + "\n" for p in prose[1:])
        + f"\nWith the defaults (`preview_steps={defaults.preview_steps}`, `preview_dt={defaults.preview_dt}`) "
        f"the observation has {layout.size} entries and the preview covers {layout.horizon:g} s.\n"
    )


def _info_of_a_step() -> dict[str, Any]:
    """The info keys of a reset and a step: of the default env, of one with a true plant that differs from the
    nominal robot, and of one in velocity mode."""
    import gymnasium as gym
    import numpy as np

    import wmr_gym  # noqa: F401

    info: dict[str, Any] = {}
    for kwargs in ({}, {"plant_robot": {"m": 4.6}}, {"action_mode": "velocity", "inner_loop": "pi"}):
        env = gym.make("WMRTrack-v0", duration=0.1, **kwargs)
        _, first = env.reset(seed=0)
        _, _, _, _, step = env.step(np.zeros(2, np.float32))
        env.close()
        for key, value in {**first, **step}.items():
            info.setdefault(key, value)
    return info


def env_info() -> str:
    """Every key of ``info`` after a real reset and step, its shape and dtype, and its meaning from the docstring's
    Info table; a key the env reports and the table lacks, or the other way round, fails."""
    import numpy as np

    section = docstring_sections()["Info"]
    meanings = {re.findall(r"``(\w+)``", row[0])[0]: row[1] for row in parse_tables(section)[0][1:]}
    info = _info_of_a_step()
    missing, stray = [k for k in info if k not in meanings], [k for k in meanings if k not in info]
    if missing or stray:
        raise ValueError(
            f"WMRTrackEnv's Info table and the env's info disagree: undocumented {missing}, "
            f"documented but never reported {stray}"
        )
    rows = []
    for key in meanings:
        array = np.asarray(info[key])
        shape = "scalar" if array.shape == () else str(array.shape)
        rows.append([f"``{key}``", f"{shape}, {array.dtype}", meanings[key]])
    prose = [p for p in section.split("\n\n") if not p.lstrip().startswith("|")]
    return rst_to_markdown("\n\n".join(prose)) + "\n\n" + _table(["key", "shape, dtype", "meaning"], rows)


def env_section(name: str) -> Callable[[], str]:
    """A docstring section as Markdown (its tables rendered as the page's generated ones are)."""

    def render() -> str:
        text = docstring_sections()[name]
        tables = parse_tables(text)
        if tables:
            kept, table_lines = [], False
            for line in text.split("\n"):
                if line.strip().startswith("|"):
                    if not table_lines:
                        kept.append(_table(tables[0][0], tables[0][1:]).rstrip("\n"))
                        tables.pop(0)
                    table_lines = True
                else:
                    table_lines = False
                    kept.append(line)
            text = "\n".join(kept)
        return rst_to_markdown(text) + "\n"

    render.__doc__ = f"The docstring's {name} section."
    return render


def env_scenarios() -> str:
    """The scenarios: their one-line descriptions, the robot's start and default duration."""
    from wmr_gym.references import SCENARIOS

    rows = []
    for name, scenario in SCENARIOS.items():
        pose = getattr(scenario.draw, "robot_pose", None)
        moving = getattr(scenario.draw, "start_moving", None)
        if pose is None:
            start = "drawn per episode"
        else:
            start = "(" + ", ".join(_angle(p) for p in pose) + ")" + (", moving" if moving else ", at rest")
        rows.append([f"``{name}``", scenario.description, start, f"{scenario.duration:g} s"])
    return _table(["scenario", "reference", "robot start (x, y, theta)", "duration"], rows)


def _angle(value: float) -> str:
    for k in (1, 2, 3, 4):
        for j in range(-8, 9):
            if j and abs(value - j * math.pi / k) < 1e-12:
                sign = "-" if j < 0 else ""
                j = abs(j)
                num = "pi" if j == 1 else f"{j}pi"
                return sign + (num if k == 1 else f"{num}/{k}")
    return f"{value:.3g}"


def env_bounds() -> str:
    """The ceilings ``wmr_gym.rules`` checks at construction (and the parameters' ranges of
    ``wmr_gym.validation``)."""
    from wmr_gym import rules
    from wmr_gym.validation import MAX_WEIGHT, PARAMETER_RANGE

    default_lanes = rules.max_num_envs(rules.make_settings([]), shared_table=True)
    rows = [
        ["reference table rows (`duration / control_dt` plus the preview)", f"{rules.MAX_REFERENCE_ROWS:,}"],
        ["preview points `preview_steps`", f"{rules.MAX_PREVIEW_STEPS:,}"],
        ["inner steps per control step (`control_dt / inner_dt`)", f"{rules.MAX_SUBSTEPS:,}"],
        ["`control_dt`", f"{rules.MAX_CONTROL_DT:g} s"],
        ["`max_tracking_error`, start pose and its noise", f"{rules.MAX_DISTANCE:g} m"],
        ["noise standard deviations", f"{rules.MAX_NOISE:g}"],
        ["`action_delay`", f"{rules.MAX_ACTION_DELAY:,} steps"],
        ["`torque_limit`", f"{rules.MAX_TORQUE:g} N m"],
        ["`robot_randomization` spread", f"{rules.MAX_SPREAD:g}"],
        [
            "reference tables of a vector env (one per lane for `random`, one shared otherwise)",
            f"{rules.MAX_TABLE_BYTES / 2**30:g} GiB",
        ],
        [
            "`num_envs`: a vector env's state, reference and observation arrays (`wmr_gym.rules.vector_env_bytes`; "
            f"{default_lanes:,} lanes with the defaults)",
            f"{rules.MAX_VECTOR_BYTES / 2**30:g} GiB",
        ],
        [
            "`initial_velocity`",
            f"`abs(v) <= {rules.VELOCITY_BOUND:g} a`, `abs(w) <= {rules.VELOCITY_BOUND:g} b` (the "
            "observation space's and the termination's bounds)",
        ],
        ["every `RobotParams` field (SI units)", f"[{PARAMETER_RANGE[0]:g}, {PARAMETER_RANGE[1]:g}]"],
        ["every `CostWeights` weight", f"[0, {MAX_WEIGHT:g}]"],
    ]
    return _table(["what", "ceiling"], rows)


GENERATORS: dict[str, Callable[[], str]] = {
    "env-arguments": env_arguments,
    "env-robustness": env_robustness,
    "env-observation": env_observation,
    "env-info": env_info,
    "env-scenarios": env_scenarios,
    "env-bounds": env_bounds,
    **{f"env-{name.lower().replace(' ', '-')}": env_section(name) for name in PROSE_SECTIONS},
}
