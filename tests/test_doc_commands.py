"""Every command the docs and the configs print parses with the command's own parser, and the configs and models it
names exist: a renamed flag, a required argument left out or a config renamed fails here, not for a reader.

Only the parsing is checked: what an entry point validates after it (develop's refusal of held-out seeds, a config's
contents) is its own tests' business."""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
import tomllib
from pathlib import Path
from typing import Any, Callable

import pytest

from agents.cli import AGENT_MODULES

for _module in AGENT_MODULES:  # without the agents extra the wmr-* commands refuse to start
    pytest.importorskip(_module)

from agents.suite import COMPENSATIONS  # noqa: E402  (needs the agents extra)

ROOT = Path(__file__).resolve().parents[1]

#: The console scripts of pyproject.toml, by the function each runs.
SCRIPTS: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
#: What a ``<name>`` of the docs becomes; a path with it in is not looked for.
PLACEHOLDER = "placeholder"
COMMAND = re.compile(
    r"(python -m (?:agents|baselines)\.\w+|" + "|".join(sorted(SCRIPTS, key=len, reverse=True)) + r")(?![\w-])"
)


def _markdown_commands(text: str) -> list[str]:
    """The commands in a page's shell blocks (continuations joined, comments dropped, one per ``&&``/``;``/``|``)
    and in its inline code spans outside blocks (which may wrap across lines)."""
    found: list[str] = []
    prose: list[str] = []
    block: list[str] | None = None
    shell = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            if block is None:
                block, shell = [], line.strip().strip("`") in ("bash", "sh", "console")
                continue
            if shell:
                for command in "\n".join(block).replace("\\\n", " ").splitlines():
                    if not command.lstrip().startswith("#"):
                        found += re.split(r"&&|;|\|", re.sub(r"\s#\s.*$", "", command))
            block = None
        elif block is not None:
            block.append(line)
        else:
            prose.append(line)
    found += re.findall(r"`([^`]+)`", "\n".join(prose))
    return [" ".join(s.split()) for s in found]


def _config_commands(text: str) -> list[str]:
    """The commands in a config's leading comments, written there in parentheses."""
    comments = " ".join(line.lstrip("# ").strip() for line in text.splitlines() if line.startswith("#"))
    return re.findall(r"\(((?:python -m agents\.\w+|wmr-\w+) [^();,]*)", comments)


def _documented_commands() -> list[tuple[str, str]]:
    """``(where, command)`` for every command with at least one argument (a bare name is prose about the tool)."""
    pages = [ROOT / "README.md", ROOT / "agents" / "README.md", *sorted(ROOT.glob("docs/*.md"))]
    pages += sorted(ROOT.glob("agents/models/*/README.md"))
    sources = [(p, _markdown_commands(p.read_text())) for p in pages]
    sources += [(p, _config_commands(p.read_text())) for p in sorted(ROOT.glob("agents/configs/*.toml"))]
    out = []
    for path, spans in sources:
        for span in spans:
            match = COMMAND.search(span)
            if match and span[match.end() :].strip():
                out.append((str(path.relative_to(ROOT)), span[match.start() :].strip()))
    return out


def _argv(command: str) -> tuple[str, list[str]]:
    """The command's entry point and its arguments, with the docs' placeholders made concrete: ``<k>`` and ``$s``
    a seed, ``$(seq a b)`` its ends, ``<name>`` a name, and an elision ``...`` dropped."""
    command = re.sub(r"\$\(seq (\d+) (\d+)\)", r"\1 \2", command)
    command = re.sub(r"<(k|seed)>|\$s\b|\$k\b", "0", command)
    command = re.sub(r"<[^<>]+>", PLACEHOLDER, command)
    match = COMMAND.match(command)
    assert match is not None
    head = match.group(1)
    target = SCRIPTS.get(head) or f"{head.split()[-1]}:main"
    return target, [t for t in shlex.split(command[match.end() :]) if t != "..."]


class _Parsed(Exception):
    def __init__(self, namespace: argparse.Namespace) -> None:
        self.namespace = namespace


COMMANDS = _documented_commands()


def test_the_docs_have_commands_to_check() -> None:
    # Guards the extraction itself: the pages print dozens of commands, each family's among them.
    assert len(COMMANDS) > 50
    assert any("agents.search" in c and "ars-delay.toml" in c for _, c in COMMANDS)
    assert any(c.startswith("python -m agents.develop runs/mine+aware") for _, c in COMMANDS)  # a shell block's


def _shipped_by_docs(family: str) -> bool:
    """Whether a documented ``agents.ship`` command writes ``agents/models/<family>`` (its second positional)."""
    for _, command in COMMANDS:
        if command.startswith("python -m agents.ship "):
            positional = [t for t in _argv(command)[1] if not t.startswith("-")]
            if len(positional) > 1 and positional[1] == family:
                return True
    return False


def _problem(command: str, monkeypatch: pytest.MonkeyPatch) -> str | None:
    """What is wrong with a documented command (it does not parse, or names a config or model that does not
    exist), or None."""
    target, argv = _argv(command)
    module, function = target.split(":")
    entry: Callable[[list[str]], Any] = getattr(importlib.import_module(module), function)
    parse = argparse.ArgumentParser.parse_known_args

    # parse_known_args is what parse_args calls, so an entry point using either stops here; none of ours takes
    # unknown arguments, so they are refused as parse_args would.
    def parse_only(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> Any:
        namespace, extras = parse(self, args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        raise _Parsed(namespace)

    with monkeypatch.context() as patch:
        patch.setattr(argparse.ArgumentParser, "parse_known_args", parse_only)
        try:
            entry(argv)
        except SystemExit as exc:  # argparse's error (2), its message on stderr
            return f"does not parse (exit {exc.code})"
        except _Parsed:
            pass
        else:
            return "ran without parsing its arguments"
    for token in argv:
        path = re.sub(rf"\+({'|'.join(COMPENSATIONS)})$", "", token.split("=")[-1])
        shipped = re.match(r"agents/models/([^/]+)", path)
        if (
            shipped
            and not (ROOT / "agents" / "models" / shipped.group(1)).exists()
            and _shipped_by_docs(shipped.group(1))
        ):
            continue  # a family the docs' own commands ship first (`runs/mine` as `mine`)
        if re.match(r"(agents|docs)/", path) and PLACEHOLDER not in path and not (ROOT / path).exists():
            return f"names {path}, which does not exist"
    return None


@pytest.mark.parametrize(
    ("command", "problem"),
    [
        ("python -m agents.search --config agents/configs/ars-delay.toml --seed <k>", "does not parse"),
        ("wmr-train --algo dagger --config agents/configs/no-such.toml --out runs/x", "names agents/configs/no-such"),
        ("python -m agents.develop agents/models/ars-delay+aware --scenario random", "names agents/models/ars-delay"),
        ("wmr-benchmark --suite nominal", "does not parse"),
        ("wmr-benchmark --policy agents/models/dagger-mpc/seed9", "names agents/models/dagger-mpc/seed9"),
        ("python -m agents.recovery docs/figures/robustness-adrc-mpc-aware --nominal", "does not parse"),
    ],
)
def test_a_wrong_command_is_caught(command: str, problem: str, monkeypatch: pytest.MonkeyPatch) -> None:
    assert problem in (_problem(command, monkeypatch) or "")


@pytest.mark.parametrize(("where", "command"), COMMANDS, ids=[f"{w}:{c[:60]}" for w, c in COMMANDS])
def test_documented_command_parses(where: str, command: str, monkeypatch: pytest.MonkeyPatch) -> None:
    problem = _problem(command, monkeypatch)
    assert problem is None, f"{where}: `{command}` {problem}"
