"""Every command's ``--help`` is plain text that shows each default and ends with an example, and
``--version`` prints ``PROG VERSION``.

The parsers are built in-process (one subprocess per command would take a minute); two real
subprocesses check that the installed console scripts and ``python -m`` reach the same parsers.
"""

from __future__ import annotations

import argparse
import importlib
import re
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest
from teleop import __version__
from teleop.shared.runtime.cli import HelpFormatter
from teleop.shared.runtime.daemon_cli import build_parser as daemon_parser

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
#: Tools run as ``python -m teleop.tools.NAME`` (no console script): NAME and the module with the parser.
MODULE_TOOLS = {"bench": "bench.suite", "bench.flood": "bench.flood", "bench.operator_flood": "bench.operator_flood",
                "bench.telemetry": "bench.telemetry", "bench.viewer": "bench.viewer",
                "bench.worker_memory": "bench.worker_memory", "bench.world": "bench.world",
                "screenshot": "screenshot"}  # fmt: skip
REST = re.compile(r"``|:(mod|func|class|meth|data|attr):|::\s*$", re.M)


def parser_builder(target: str) -> Callable[[], argparse.ArgumentParser]:
    """The parser-building function behind a console script's ``module:main``."""
    module_name, _ = target.split(":")
    if module_name.endswith("_station.__main__"):  # the daemons' parser is shared by both sides
        side = module_name.split(".")[1].removesuffix("_station")
        return lambda: daemon_parser(side)
    return importlib.import_module(module_name).build_parser  # type: ignore[no-any-return]


COMMANDS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    **{name: parser_builder(target) for name, target in SCRIPTS.items()},
    **{
        f"python -m teleop.tools.{name}": importlib.import_module(f"teleop.tools.{module}").build_parser
        for name, module in MODULE_TOOLS.items()
    },
}


def option_blocks(help_text: str) -> dict[str, str]:
    """Each option's help entry, by every one of its flags (the entry's lines joined)."""
    blocks: dict[str, str] = {}
    current: list[str] = []
    for line in [*help_text.splitlines(), ""]:
        if re.match(r"^  -", line) or not line.startswith("      "):
            if current:
                entry = " ".join(part.strip() for part in current)
                invocation = current[0].strip().split("  ")[0]  # "--out DIR" or "--mode {..}, -m {..}"
                for flag in re.findall(r"(?:^|, )(--?[\w-]+)", invocation):
                    blocks[flag] = entry
            current = [line] if re.match(r"^  -", line) else []
        else:
            current.append(line)
    return blocks


def in_required_group(parser: argparse.ArgumentParser, action: argparse.Action) -> bool:
    return any(g.required and action in g._group_actions for g in parser._mutually_exclusive_groups)


def test_every_tool_with_a_main_has_a_parser_here() -> None:
    """A new tool cannot dodge these checks: every tools/*.py and tools/bench/*.py with a main() is a command above."""
    walked = {t.split(":")[0] for t in SCRIPTS.values()} | {f"teleop.tools.{m}" for m in MODULE_TOOLS.values()}
    modules = [*(ROOT / "tools").glob("*.py"), *(ROOT / "tools" / "bench").glob("*.py")]
    with_main = {
        "teleop." + ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for p in modules
        if "\ndef main(" in p.read_text()
    }
    assert with_main <= walked, with_main - walked


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_is_plain_text_with_defaults_and_an_example(command: str) -> None:
    parser = COMMANDS[command]()
    assert parser.formatter_class is HelpFormatter, "build it with teleop.shared.runtime.cli.command_parser"
    text = parser.format_help()
    assert not REST.search(text), REST.search(text)
    assert parser.description and len(parser.description) > 30
    # ends with an example: an "Example(s):" paragraph of command lines of this very command
    head, sep, examples = text.rstrip().rpartition("\n\nExample")
    assert sep and examples.split("\n", 1)[0] in ("s:", ":"), text[-400:]
    lines = [line for line in examples.splitlines()[1:] if line.strip()]
    assert lines and all(line.startswith(f"  {command} ") or line == f"  {command}" for line in lines), lines
    blocks = option_blocks(text)
    for action in parser._actions:
        if not action.option_strings or action.nargs == 0 or action.help == argparse.SUPPRESS:
            continue
        if in_required_group(parser, action):
            continue
        if action.required:  # nothing to default to: the help says so
            assert "(required)" in blocks[action.option_strings[0]], f"{command} {action.option_strings[0]}"
            continue
        entry = blocks[action.option_strings[0]]
        assert "default" in entry.lower(), f"{command} {action.option_strings[0]}: no default shown: {entry!r}"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_version(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        COMMANDS[command]().parse_args(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"{command.removeprefix('python -m ')} {__version__}\n"


def test_version_is_the_package_version() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert __version__ == project["version"]


@pytest.mark.multiprocess
def test_console_script_and_module_reach_the_same_parsers() -> None:
    """Two real processes: the installed ``teleop-sim --version`` and ``python -m teleop.local_station --help``."""
    script = Path(sys.executable).parent / "teleop-sim"
    proc = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout == f"teleop-sim {__version__}\n", proc
    proc = subprocess.run([sys.executable, "-m", "teleop.local_station", "--help"], capture_output=True, text=True,
                          timeout=60, cwd=Path.home())  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == daemon_parser("local").format_help().replace("\r", "")


def test_demo_says_where_the_daemons_ran() -> None:
    """The closing line names the placement the run used, not "loopback" whatever it was."""
    from teleop.tools.pair import Placement, meeting, placement_words

    assert placement_words(meeting("tcp/127.0.0.1:7447", router=False), hosts="one", router=False) == (
        "both daemons on this host, the remote listening on tcp/127.0.0.1:7447"
    )
    router = meeting("tcp/127.0.0.1:7448", router=True)
    assert placement_words(router, hosts="one", router=True).endswith("through a teleop-router at tcp/127.0.0.1:7448")
    two = Placement(net={"local": ["--connect", "tcp/10.9.0.2:7447"], "remote": ["--listen", "tcp/10.9.0.2:7447"]})
    words = placement_words(two, hosts="two", router=False)
    assert "loopback" not in words and "two network namespaces" in words and "tcp/10.9.0.2:7447" in words


def test_readme_lists_every_command_and_make_target() -> None:
    """README's "Commands" section names every console script, every python -m tool and every make target."""
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Commands") : readme.index("\n## ", readme.index("## Commands") + 1)]
    phony = re.search(r"^\.PHONY:(.*)$", (ROOT / "Makefile").read_text(), re.M)
    assert phony is not None
    for name in SCRIPTS:
        assert f"`{name}" in section, name
    for module in MODULE_TOOLS:
        assert module in section, module
    for target in phony.group(1).split():
        assert f"`make {target}`" in section, target
    assert "--compare" in section
