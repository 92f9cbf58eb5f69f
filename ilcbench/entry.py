"""The console entry point, importing nothing heavy before an interrupt can be handled:
Ctrl-C while ilcbench loads exits 130 without a traceback.

An interrupted or terminated process leaves through ``os._exit`` once its output is flushed:
its files are final by then, and the interpreter's own shutdown would otherwise turn a
KeyboardInterrupt seen on the way out into death by SIGINT (exit status -2, not 130).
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
        if exc.code in (130, 143):
            _leave(exc.code)
        raise
    except KeyboardInterrupt:
        _leave(130, "interrupted\n")
