"""A stand-in for the rig, in the place of your own lab script: it reads a session's pending
input, runs one trial with it on the spec's rehearsal machine (``plant.rehearsal``: the
simulated machine, its own clock, rate, delay and noise) and writes the log a rig would.

    python examples/rig.py SESSION_DIR LOG.csv [--outlier]

A real rig does the same three things: read ``SESSION_DIR/next_input.csv`` (or
``next_input.npy``), play it, and log time, inputs and outputs in any format ilcbench ingests
(CSV, Parquet, HDF5); then ``ilcbench session record SESSION_DIR LOG.csv``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ilcbench.machine import Session
from ilcbench.machine.rehearse import Machine


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        sys.exit(__doc__)
    session = Session(Path(argv[0]))
    _, u = session.next_input()            # (t, u) on the grid
    machine = Machine(session.experiment)
    machine.log(u, Path(argv[1]), spike=1.0 if "--outlier" in argv else 0.0)
    print(f"logged {argv[1]}")


if __name__ == "__main__":
    main(sys.argv[1:])
