"""A helper process that loads the plotting libraries while a run or a sweep goes on, then
draws its figures.

Figures need matplotlib: 0.35-0.6 s of imports, measured, before they take about as long
again to draw; a sweep's also pandas (0.3 s more, kept off the path of a run's figures).
``ilcbench run`` and ``ilcbench sweep`` fork this helper first thing, while the driver
imports the run machinery on one core and the other is idle: the imports happen there.
When the work is done the driver names its directory; the helper reads it back, draws the
figures (side by side, :func:`ilcbench.figures.plots.draw_side_by_side`) and answers with
their paths or the error. If the helper cannot start or dies, the driver
draws them itself.

The helper and its copies are a process group of their own: Ctrl-C reaches the driver only
(which decides what an interrupt stops), ``close`` ends them all, and the helper leaves by
itself when the driver's end of the pipe closes or the driver is gone.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..rundir import layout

# what each kind of figures reads its directory with, loaded before the driver asks
PRELOAD = {"run": ("h5py", "ilcbench.result"), "sweep": ("pandas", "ilcbench.campaign.results")}


def _serve(conn, drivers_end, driver: int, kind: str) -> None:
    import signal

    drivers_end.close()          # else this copy of it would keep the pipe open forever
    try:
        os.setpgid(0, 0)
    except OSError:              # close() then ends this process alone
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        _load(kind)
    except Exception:  # noqa: BLE001 - drawing will say what is missing
        pass
    while True:
        try:
            while not conn.poll(0.25):
                if os.getppid() != driver:   # killed (its workers may still hold the pipe)
                    os._exit(0)
            kind, where = conn.recv()
        except (EOFError, OSError):
            os._exit(0)
        try:
            answer = (True, [str(p) for p in DRAW[kind](Path(where), parallel=True)])
        except BaseException as exc:  # noqa: BLE001 - reported by the driver
            answer = (False, f"{type(exc).__name__}: {exc}")
        try:
            conn.send(answer)
        except (OSError, ValueError):
            os._exit(0)


def _load(kind: str) -> None:
    """Import what the figures of ``kind`` read with, and pyplot. Nothing is drawn ahead: a
    throwaway figure (to fill matplotlib's font, glyph and mathtext caches once for the
    copies) saved 0.1 s of drawing but cost more. A run's driver asks for its figures
    about when pyplot is loaded, so it only delayed them (a Delchev run's figures drawn by
    2.13-2.24 s with it, 1.76-1.91 s without); a sweep's workers take every core, and its
    0.45 s of CPU slowed their runs (the 64-combination sweep of `make bench` 0.3-1.6 s
    slower with it in 5 of 7 pairs, measured)."""
    import importlib

    from .plots import _plt

    for module in PRELOAD[kind]:
        importlib.import_module(module)
    _plt()


def sweep_figures(out: Path, parallel: bool = False) -> list[Path]:
    """The figures of the sweep in ``out``, drawn from its files into ``out/plots``."""
    from ..campaign.results import load_sweep
    from .plots import sweep_plots

    return sweep_plots(load_sweep(out), Path(out) / layout.PLOTS, parallel=parallel)


def run_figures(run_dir: Path, parallel: bool = False) -> list[Path]:
    """The figures of the run in ``run_dir``, drawn from its files into ``run_dir/plots``."""
    from ..result import Result
    from .plots import draw_run_plots

    return draw_run_plots(Result.from_dir(run_dir), Path(run_dir) / layout.PLOTS, parallel=parallel)


DRAW = {"sweep": sweep_figures, "run": run_figures}


class FigureHelper:
    """The helper process; ``FigureHelper.start()`` is None where it cannot be forked."""

    def __init__(self, process, conn):
        self.process, self.conn = process, conn

    @classmethod
    def start(cls, kind: str = "run") -> FigureHelper | None:
        """A helper for ``kind`` ("run" or "sweep") figures: it loads what they read
        with (it draws either)."""
        import multiprocessing

        if "fork" not in multiprocessing.get_all_start_methods() or (os.cpu_count() or 1) < 2:
            return None
        ctx = multiprocessing.get_context("fork")
        try:
            mine, theirs = ctx.Pipe()
            process = ctx.Process(target=_serve, args=(theirs, mine, os.getpid(), kind),
                                  daemon=True, name="ilcbench-figures")
            process.start()
        except OSError:
            return None
        theirs.close()
        return cls(process, mine)

    def draw(self, kind: str, where: Path, timeout: float = 600.0) -> list[Path]:
        """The figures of the ``kind`` ("run" or "sweep") directory ``where``, drawn by the
        helper; by this process if the helper is gone. A figure that fails raises
        RuntimeError with the helper's message."""
        try:
            self.conn.send((kind, str(where)))
            if self.conn.poll(timeout):
                ok, value = self.conn.recv()
                if not ok:
                    raise RuntimeError(value)
                return [Path(p) for p in value]
        except (OSError, EOFError):
            pass
        self.close()
        return DRAW[kind](Path(where))      # here, one by one: this process has threads now

    def sweep_figures(self, out: Path) -> list[Path]:
        return self.draw("sweep", out)

    def run_figures(self, run_dir: Path) -> list[Path]:
        return self.draw("run", run_dir)

    def close(self) -> None:
        """End the helper and any copy of it still drawing."""
        import signal

        try:
            self.conn.close()
        except OSError:
            pass
        try:
            os.killpg(self.process.pid, signal.SIGKILL)
        except OSError:         # gone already, or not yet a group of its own
            self.process.kill()
        self.process.join(1.0)
