"""The console entry point, importing nothing heavy before an interrupt can be handled:
Ctrl-C while ilcbench loads exits 130 without a traceback."""

import sys


def main() -> None:
    try:
        from .cli import main as cli_main
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        sys.exit(130)
    cli_main()
