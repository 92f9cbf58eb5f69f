"""Where a sweep's combinations run: anything that can submit a function and say which
futures are done. The sweep logic does not know which backend it has.

* :class:`Inline`: in this process, one after another (``--workers 1``);
* :class:`LocalPool`: worker processes on this machine (the default), started at once and
  warmed up (ilcbench imported, the compiled kernel loaded) while the driver plans; workers
  ignore Ctrl-C (the driver stops them) and exit when the driver is gone;
* :class:`DaskExecutor`: a Dask distributed cluster (``--executor dask``): the scheduler at
  ``--scheduler ADDRESS`` or ``$DASK_SCHEDULER_ADDRESS``, else a ``LocalCluster``. A worker
  that dies mid-combination is retried by Dask; workers write into the shared results
  directory.
"""

from __future__ import annotations

import os
import signal
import threading
import time

from ..errors import EnvironmentFailure


class Executor:
    workers: int = 1

    def submit(self, fn, arg):
        raise NotImplementedError

    def wait(self, futures, timeout: float):
        """(done, pending) after at most ``timeout`` seconds."""
        raise NotImplementedError

    def result(self, future):
        return future.result()

    def stop(self) -> None:
        """Cancel what has not started and end the workers (their runs say terminated)."""

    def close(self) -> None:
        """Release the workers after a finished sweep."""


class _Call:
    """A deferred call: Inline's future, run when its result is asked for."""

    def __init__(self, fn, arg, order: int):
        self.fn, self.arg, self.order = fn, arg, order


class Inline(Executor):
    """In the calling process, in order: Ctrl-C reaches the running combination's loop
    directly."""

    def __init__(self):
        self.count = 0

    def submit(self, fn, arg):
        self.count += 1
        return _Call(fn, arg, self.count)

    def wait(self, futures, timeout):
        first = min(futures, key=lambda f: f.order)
        return {first}, set(futures) - {first}

    def result(self, future):
        return future.fn(future.arg)


BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """Make this process's linear algebra single-threaded, unless the user chose a thread
    count: a sweep already runs a process per core, and more threads only compete for the
    cores. It must come before numpy is imported. OpenBLAS's idle threads also spin after
    it loads: 0.23 s of CPU per process, measured (numpy and scipy bring one library each),
    taken from the driver and the figure helper while the sweep starts. Dask's nanny does
    the same for its workers."""
    for name in BLAS_THREADS:
        os.environ.setdefault(name, "1")


def _warm(worker: bool = True) -> None:
    """Import what a run needs and start numba's compiler runtime, which the first compiled
    call of a process loads (a third of a second, measured): a forked worker inherits it
    from the driver, a spawned one pays it at its start, not on its first combination."""
    import h5py  # noqa: F401 - each of these cost a worker's first run 30 ms
    import numpy as np

    from .. import runner
    from ..jit import call
    from ..rundir import writer as storage  # noqa: F401
    from ..simulation.engine import error_stats

    runner._versions(), runner._git_info()   # every run's meta.json names them (cached)

    args = (np.zeros((1, 1)), np.zeros(1, dtype=np.int64), np.empty(4))
    if worker:
        error_stats(*args)       # a SIGTERM now leaves at once (_on_sigterm): nothing to defer
    else:
        call(error_stats, *args)     # the driver: Ctrl-C waits for the load (see jit.call)


_busy = threading.Event()     # set while a local worker runs a combination


def _on_sigterm(signum, frame):
    """In a run: end it as ``terminated`` (its files final). Otherwise (importing, idle):
    leave at once and quietly."""
    if _busy.is_set():
        from ..interrupts import Terminated

        raise Terminated()
    os._exit(143)


def _in_worker(fn, arg):
    _busy.set()
    try:
        return fn(arg)
    finally:
        _busy.clear()


def _worker_init(parent: int) -> None:
    """A local worker ignores Ctrl-C (the driver stops it), ends its run as ``terminated``
    on SIGTERM, exits by itself when the driver is gone, and warms up (every worker: a
    warm-up task could be taken twice by the first worker to start)."""
    from ..interrupts import keep_interrupts

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    keep_interrupts()

    def watch():
        while os.getppid() == parent:
            time.sleep(0.25)
        os.kill(os.getpid(), signal.SIGTERM)   # the run in progress ends as terminated
        time.sleep(3.0)
        os._exit(143)

    threading.Thread(target=watch, daemon=True, name="ilcbench-parent-watch").start()
    one_blas_thread()     # a spawned worker has not imported numpy yet (a forked one has)
    try:
        _warm()
    except Exception:  # noqa: BLE001 - the first combination reports what is wrong
        pass


class WorkersDied(EnvironmentFailure):
    """Every local worker process died before it ran anything: with the ``spawn`` (or
    ``forkserver``) start method the most common cause by far is a script that starts a
    campaign at module level, without ``if __name__ == "__main__":`` (each worker re-imports
    the main module, so starts the campaign again, which multiprocessing refuses)."""

    def __init__(self, start: str):
        super().__init__(died_message(start))


def _main_call_site() -> tuple[str, int | None, bool] | None:
    """(the main script, the line of its frame on the stack now, whether its text has a
    ``__name__ == "__main__"`` guard); None without a main script file (an interactive
    session, ``python -c``, a notebook)."""
    import re
    import sys
    import traceback

    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if not path or getattr(main, "__spec__", None) is not None:   # `python -m`: a module
        return None
    real = os.path.realpath(path)
    line = None
    for frame in traceback.extract_stack():
        if os.path.realpath(frame.filename) == real:
            line = frame.lineno
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError:
        text = ""
    guarded = re.search(r"""__name__\s*==\s*['"]__main__['"]""", text) is not None
    return path, line, guarded


def died_message(start: str) -> str:
    """What to say when every worker died at start-up (see :class:`WorkersDied`)."""
    why = (f"multiprocessing's '{start}' start method re-imports the main module in every "
           f"worker, so a campaign started at its top level starts again in each worker, "
           f"which multiprocessing refuses")
    site = _main_call_site() if start != "fork" else None
    if site is None:
        return ("every worker process died at start-up, before running any combination; "
                + (f"{why}: a script that starts the campaign needs it under "
                   f"`if __name__ == \"__main__\":`" if start != "fork" else
                   "see the workers' messages above"))
    path, line, guarded = site
    where = f"{path}:{line}" if line else path
    if guarded:
        return (f"{where}: every worker process died at start-up, before running any "
                f"combination (see the workers' messages above); if the campaign is started "
                f"outside the script's `if __name__ == \"__main__\":` block, move it inside: "
                f"{why}")
    return (f"{where}: every worker process died at start-up, before running any "
            f"combination: the script has no `if __name__ == \"__main__\":` guard; {why}. "
            f"Put the campaign under it:\n    if __name__ == \"__main__\":\n        "
            f"sw = api.sweep(...)")


class LocalPool(Executor):
    """Worker processes on this machine, started at once and warmed up (while the driver
    plans).

    ``start="spawn"`` (the default) is safe from any program, threads included. The command
    line, which has no thread of its own yet when it starts the pool, asks for ``fork`` after
    importing the run machinery and starting numba's runtime (see :func:`start_local`): the
    workers then inherit numpy, numba, h5py and ilcbench instead of loading them again (a
    second of CPU each, measured 0.9 s of wall time on the 64-combination sweep of
    ``make bench``)."""

    def __init__(self, workers: int | None = None, start: str = "spawn"):
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        self.workers = max(1, workers or os.cpu_count() or 1)
        self.pool = ProcessPoolExecutor(max_workers=self.workers,
                                        mp_context=get_context(start),
                                        initializer=_worker_init, initargs=(os.getpid(),))
        # ProcessPoolExecutor starts its workers on demand: one no-op task each starts them
        self.warming = [self.pool.submit(os.getpid) for _ in range(self.workers)]

        self.start = start

    def submit(self, fn, arg):
        return self.pool.submit(_in_worker, fn, arg)

    def wait(self, futures, timeout):
        from concurrent.futures import FIRST_COMPLETED, wait

        done, pending = wait(futures, timeout=timeout, return_when=FIRST_COMPLETED)
        return done, pending

    def result(self, future):
        """A combination's summary; :class:`WorkersDied` when the pool broke before any
        worker ever ran a task (every worker died at start-up: nothing a row can say)."""
        from concurrent.futures.process import BrokenProcessPool

        try:
            return future.result()
        except BrokenProcessPool:
            if not any(w.done() and not w.cancelled() and w.exception() is None
                       for w in self.warming):
                raise WorkersDied(self.start) from None
            raise

    def stop(self):
        procs = list((getattr(self.pool, "_processes", None) or {}).values())
        self.pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            try:
                os.kill(proc.pid, signal.SIGTERM)
            except (OSError, AttributeError):
                pass
        deadline = time.monotonic() + 2.0
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()

    def close(self):
        # the idle workers exit while the driver draws the figures (joined at exit)
        self.pool.shutdown(wait=False)


class DaskExecutor(Executor):
    """Dask distributed: an existing scheduler, or a LocalCluster of ``workers`` processes
    (one thread each: the kernel holds the GIL)."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None,
                 retries: int = 3):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            from ..errors import UsageError

            raise UsageError("--executor dask needs Dask: pip install 'ilcbench[dask]'") \
                from None
        self.retries = retries
        address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
        self.cluster = None
        if address:
            try:
                self.client = Client(address, timeout=10)
            except (OSError, TimeoutError, ValueError) as exc:
                from ..errors import EnvironmentFailure

                raise EnvironmentFailure(f"cannot reach the Dask scheduler at {address}: "
                                         f"{exc}") from None
        else:
            self.cluster = LocalCluster(n_workers=max(1, workers or os.cpu_count() or 1),
                                        threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=40)
            self.client = Client(self.cluster)
        self.workers = max(1, len(self.client.scheduler_info().get("workers", {})))

    def submit(self, fn, arg):
        return self.client.submit(fn, arg, pure=False, retries=self.retries)

    def wait(self, futures, timeout):
        from distributed import wait
        from distributed.client import FIRST_COMPLETED

        try:
            done, pending = wait(list(futures), timeout=timeout, return_when=FIRST_COMPLETED)
        except TimeoutError:
            return set(), set(futures)
        return set(done), set(pending)

    def stop(self):
        self.close()

    def close(self):
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


KINDS = ("local", "dask")


def check_kind(kind: str) -> None:
    if kind not in KINDS:
        from ..errors import UsageError

        raise UsageError(f"--executor {kind}: choose {' or '.join(KINDS)}")


def make(kind: str = "local", workers: int | None = None, scheduler: str | None = None,
         jobs: int | None = None, start: str = "spawn") -> Executor:
    """The executor a sweep asked for; ``jobs`` caps local workers at the work there is."""
    check_kind(kind)
    if kind == "dask":
        return DaskExecutor(workers, scheduler)
    n = max(1, workers or os.cpu_count() or 1)
    if jobs is not None:
        n = max(1, min(n, jobs))
    return Inline() if n == 1 else LocalPool(n, start)


def start_local(kind: str, workers: int | None, scheduler: str | None) -> Executor:
    """The command line's executor: local workers forked (where the platform can) from a
    driver that has imported the run machinery, started numba's runtime (:func:`_warm`) and
    started no thread yet."""
    import multiprocessing

    check_kind(kind)
    if kind != "dask" and "fork" in multiprocessing.get_all_start_methods():
        _warm(worker=False)      # once, here: every worker inherits it
        return make(kind, workers, scheduler, start="fork")
    return make(kind, workers, scheduler)
