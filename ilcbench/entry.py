"""The console entry point, importing nothing heavy before an interrupt can be handled:
Ctrl-C while ilcbench loads exits 130 without a traceback.

A command leaves through ``os._exit`` once its output is flushed: its files are final by
then (every writer closes its own), and the interpreter's shutdown adds nothing but time and
risk: joining idle sweep workers and finalising numba, h5py and matplotlib took 0.3 s after
a sweep (measured), and it would turn a KeyboardInterrupt seen on the way out into death by
SIGINT (exit status -2, not 130). An exception that escapes still prints its traceback.
"""

import os
import sys


def _leave(code: int, message: str | None = None) -> None:
    try:
        if message:
            sys.stderr.write(message)
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


def main() -> None:
    try:
        from .cli import main as cli_main
    except KeyboardInterrupt:
        _leave(130, "interrupted\n")
    try:
        cli_main()
    except SystemExit as exc:
        if exc.code is None or isinstance(exc.code, int):
            _leave(exc.code or 0)
        raise
    except KeyboardInterrupt:
        _leave(130, "interrupted\n")
    _leave(0)
