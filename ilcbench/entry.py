"""The console entry point, importing nothing heavy before an interrupt can be handled:
Ctrl-C while ilcbench loads exits 130 without a traceback.

A command leaves through ``os._exit`` once its output is flushed: its files are final by
then (every writer closes its own), and the interpreter's shutdown adds nothing but time and
risk: joining idle sweep workers and finalising numba, h5py and matplotlib took 0.3 s after
a sweep (measured), and it would turn a KeyboardInterrupt seen on the way out into death by
SIGINT (exit status -2, not 130). An exception that escapes still prints its traceback.
The command also collects garbage less often than Python's default
(:func:`fewer_collections`).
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


def fewer_collections() -> None:
    """One young garbage collection per 200,000 new objects instead of 700. A command's
    start-up (imports, the spec's models, numba's types: 110,000 objects that live as long
    as the process) was the collector's whole work, 170 collections that found nothing: 54
    ms of a 1.1 s run (measured; the run 1.08 -> 1.02 s median, A/B 12 times). Now there
    is none in a run's start, and still one per 20-40 MB of cyclic garbage. The command
    only: importing ilcbench leaves a program's collector alone."""
    import gc

    gc.set_threshold(200_000, *gc.get_threshold()[1:])


def main() -> None:
    fewer_collections()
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
