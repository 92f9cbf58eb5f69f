"""A stand-in for the rig, in the place of your own lab script: it reads a session's pending
input, runs one trial with it on the spec's rehearsal machine (``plant.rehearsal``: the
simulated machine, its own clock, rate, delay and noise) and writes the log a rig would.

    python examples/rig.py SESSION_DIR LOG.csv [--outlier] [--delay S] [--lead S]
                           [--tail S] [--offset S] [--no-input] [--seed N]

The options change the machine from what the spec says: ``--delay`` its transport delay,
``--lead``/``--tail`` how long it logs before and after the trial, ``--offset`` its clock's
time at the trial's start, ``--no-input`` a log without the input column (then the trial's
start must come from a trigger column, which it logs where the spec declares
``plant.log.trigger``, or be given with ``--t0`` when recording).

A real rig does the same three things: read ``SESSION_DIR/next_input.csv`` (or
``next_input.npy``), play it, and log time, inputs and outputs in any format ilcbench ingests
(CSV, Parquet, HDF5); then ``ilcbench session record SESSION_DIR LOG.csv``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ilcbench.machine import Session
from ilcbench.machine.rehearse import Machine


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("session", type=Path)
    parser.add_argument("log", type=Path)
    parser.add_argument("--outlier", action="store_true", help="a spike in the outputs")
    parser.add_argument("--delay", type=float, help="the machine's transport delay [s]")
    parser.add_argument("--lead", type=float, help="seconds logged before the trial")
    parser.add_argument("--tail", type=float, help="seconds logged after the trial")
    parser.add_argument("--offset", type=float, help="the log clock's time at the start [s]")
    parser.add_argument("--no-input", action="store_true", help="do not log the input")
    parser.add_argument("--seed", type=int, default=0, help="the noise's seed")
    args = parser.parse_args(argv)
    change = {k: v for k, v in (("delay", args.delay), ("lead", args.lead),
                                ("tail", args.tail), ("clock_offset", args.offset))
              if v is not None}
    if args.no_input:
        change["log_input"] = False
    session = Session(args.session)
    _, u = session.next_input()            # (t, u) on the grid
    machine = Machine(session.experiment, args.seed, **change)
    machine.log(u, args.log, spike=1.0 if args.outlier else 0.0)
    print(f"logged {args.log}")


if __name__ == "__main__":
    main()
