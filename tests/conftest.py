"""Shared helpers: configs, quiet runs into temporary directories, reading results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

# A suite started in the background (a shell's `cmd &`) inherits SIGINT ignored, and so
# would every process a test starts, where the Ctrl-C tests need the interrupt to arrive:
# a handled signal is reset to its default in a child, an ignored one stays ignored.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def keep_signal_handlers():
    """The CLI run in-process ignores late signals once its files are final: the test
    process's handlers are put back after each test that uses this."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def config(name: str) -> Path:
    return CONFIGS / f"{name}.yaml"


@pytest.fixture
def run(tmp_path):
    """run(config_name_or_path, *overrides) -> Result, into a fresh directory."""
    from ilcbench import api

    counter = iter(range(10_000))

    def _run(spec, *overrides, plots=False):
        path = spec if isinstance(spec, Path) or "/" in str(spec) else config(spec)
        out = tmp_path / f"run{next(counter)}"
        return api.run(path, list(overrides), out=out, plots=plots, argv=["test"])

    return _run


def cli(*args, cwd=None, timeout=300, env=None) -> subprocess.CompletedProcess:
    """The real command in a subprocess (exit codes, stderr, no traceback)."""
    env = dict(env or os.environ)
    return subprocess.run([sys.executable, "-m", "ilcbench", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd or ROOT, env=env,
                          timeout=timeout)


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def write_spec(tmp_path: Path, text: str, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path
