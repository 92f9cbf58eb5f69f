"""Every console block of the README and the docs pages runs, and prints what the page shows.

A ``console`` block is a terminal session: ``$ `` lines are commands (a trailing backslash
continues one), the lines after a command are what it prints (stdout and stderr together,
as a terminal shows them). A page runs top to bottom in a scratch directory holding the
repository's ``configs`` and ``examples``, so a later block can use what an earlier one
wrote. Numbers are compared to their printed digits; what differs from run to run is
written ``…`` in the page (a time stamp, a directory name), and a line holding only ``...``
or ``…`` stands for any number of lines. ``sh`` and ``text`` blocks are not run here
(``sh``: commands without their output, checked by ``test_usability``; ``text``: what cannot
be replayed, e.g. a Ctrl-C or a three-machine Dask cluster).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ELIDED = {"...", "…"}


def console_blocks(text: str) -> list[tuple[int, list[tuple[str, list[str]]]]]:
    """(line number, [(command, expected output lines)]) for each console block."""
    blocks = []
    for match in re.finditer(r"^```console\n(.*?)^```", text, re.S | re.M):
        line = text.count("\n", 0, match.start()) + 2
        steps: list[tuple[str, list[str]]] = []
        pending = None
        for raw in match.group(1).splitlines():
            if pending is not None:                     # a continued command
                pending += "\n" + raw
                if not raw.endswith("\\"):
                    steps.append((pending, []))
                    pending = None
            elif raw.startswith("$ "):
                if raw.endswith("\\"):
                    pending = raw[2:]
                else:
                    steps.append((raw[2:], []))
            else:
                assert steps, f"line {line}: output before any command"
                steps[-1][1].append(raw)
        blocks.append((line, steps))
    return blocks


def _pattern(line: str) -> re.Pattern:
    return re.compile(".*".join(re.escape(part) for part in line.rstrip().split("…")))


def matches(expected: list[str], actual: list[str]) -> bool:
    """``actual`` fits ``expected`` line by line, ``...`` taking any run of lines."""
    if not expected:
        return not actual
    head = expected[0]
    if head.strip() in ELIDED:
        return any(matches(expected[1:], actual[k:]) for k in range(len(actual) + 1))
    return bool(actual) and _pattern(head).fullmatch(actual[0].rstrip()) is not None and \
        matches(expected[1:], actual[1:])


def run_page(page: Path, scratch: Path) -> list[str]:
    """Run every console block of ``page``; the mismatches, each with the page's line."""
    for name in ("configs", "examples"):
        if not (scratch / name).exists():
            (scratch / name).symlink_to(ROOT / name, target_is_directory=True)
    env = os.environ | {"PATH": f"{Path(sys.executable).parent}{os.pathsep}"
                        f"{os.environ.get('PATH', '')}", "PYTHONUNBUFFERED": "1",
                        "COLUMNS": "100", "NO_COLOR": "1"}
    env.pop("FORCE_COLOR", None)
    problems = []
    for line, steps in console_blocks(page.read_text()):
        marker = "@@ilcbench-docs@@"
        script = "exec 2>&1\n" + "".join(       # $? passes the marker, for `echo $?`
            f"rc=$?; echo '{marker}'; (exit $rc)\n{command}\n" for command, _ in steps)
        proc = subprocess.run(["bash", "-c", script], cwd=scratch, env=env, text=True,
                              stdout=subprocess.PIPE, timeout=600)
        outputs = proc.stdout.split(marker + "\n")[1:]
        for (command, expected), actual in zip(steps, outputs, strict=False):
            got = actual.rstrip("\n").split("\n") if actual.strip() else []
            if not matches(expected, got):
                problems.append(f"{page.name}:{line}: $ {command}\n--- the page shows:\n"
                                + "\n".join(expected) + "\n--- it printed:\n" + "\n".join(got))
        if len(outputs) < len(steps):
            problems.append(f"{page.name}:{line}: the block stopped after {len(outputs)} of "
                            f"{len(steps)} commands")
    return problems


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_console_block_prints_what_the_page_shows(page, tmp_path):
    problems = run_page(page, tmp_path)
    assert not problems, "\n\n".join(problems)


def test_the_matcher_elides_and_compares_digits():
    assert matches(["a 1.50e+00", "...", "z"], ["a 1.50e+00", "b", "c", "z"])
    assert matches(["run directory: results/x/…"], ["run directory: results/x/2026-1"])
    assert not matches(["a 1.50e+00"], ["a 1.51e+00"])
    assert not matches(["a", "b"], ["a"])
    assert matches(["      ...", "   29  x"], ["    6  y", "   29  x"])
    blocks = console_blocks("```console\n$ echo a \\\n  b\na b\n$ true\n```\n")
    assert blocks == [(2, [("echo a \\\n  b", ["a b"]), ("true", [])])]


def test_every_page_is_reachable_from_the_readme():
    readme = (ROOT / "README.md").read_text()
    for page in PAGES[1:]:
        assert f"docs/{page.name}" in readme, page.name
