"""Signals as exceptions: Ctrl-C (SIGINT) is KeyboardInterrupt, SIGTERM is :class:`Terminated`.

A batch scheduler's SIGTERM ends a run like Ctrl-C does: the loop stops, every completed
iteration is kept and the files say ``terminated`` (exit 143). Inside
:func:`deferred_signals` both signals wait until the block is done, so an iteration is
stored whole or not at all and the final files are always written; a second signal during
that time is not another error.
"""

from __future__ import annotations

import _signal
import signal
import threading
from contextlib import contextmanager

EXIT_CODES = {"interrupted": 130, "terminated": 143}


class Terminated(BaseException):
    """SIGTERM arrived (a BaseException, like KeyboardInterrupt: no ``except Exception``
    swallows it)."""


def _raise_terminated(signum, frame):
    raise Terminated()


def install() -> None:
    """SIGTERM raises :class:`Terminated` in the main thread (SIGINT already raises
    KeyboardInterrupt). Called by the command line and by sweep workers."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)
    keep_interrupts()


def keep_interrupts() -> None:
    """A signal's exception raised while Python runs a finaliser or a weakref callback is
    "ignored" (printed with a traceback, and the interrupt is lost): send the signal again,
    so that it is raised at the next ordinary line instead."""
    import _thread
    import os
    import sys
    import time

    default = sys.__unraisablehook__

    def resend(sig, inside):
        with inside:            # the hook has returned (all but its last few bytecodes)
            time.sleep(0.01)
        os.kill(os.getpid(), sig)

    def hook(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt | Terminated):
            sig = signal.SIGINT if isinstance(unraisable.exc_value, KeyboardInterrupt) \
                else signal.SIGTERM
            # from another thread, once this hook is done: a signal that arrives while it
            # runs is raised inside it, and lost again (threading.Timer's start() waits for
            # its thread, which under load could fire first: a test caught it)
            inside = _thread.allocate_lock()
            inside.acquire()
            try:
                _thread.start_new_thread(resend, (sig, inside))
            except RuntimeError:        # the interpreter is shutting down: nothing to stop
                pass
            inside.release()
            return
        default(unraisable)

    sys.unraisablehook = hook


def ignore() -> None:
    """From now on SIGINT and SIGTERM do nothing: the work is done and its files are final;
    only the exit code is left to report (a late Ctrl-C must not kill the process with a
    different one, or print a traceback)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


_depth = 0
_pending: list[int] = []


def _defer(signum, frame):
    _pending.append(signum)


@contextmanager
def deferred_signals(reraise: bool = True):
    """SIGINT and SIGTERM wait until the block is done; then the first one is raised (or,
    with ``reraise=False``, dropped: the work it would have stopped is finished anyway)."""
    global _depth
    if threading.current_thread() is not threading.main_thread() or _depth:
        _depth += bool(_depth)
        try:
            yield
        finally:
            _depth -= bool(_depth)
        return
    # the C functions: signal.signal's enum conversions cost 10x the system calls, and
    # this runs twice per iteration
    previous = {s: _signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        _signal.signal(s, _defer)
    _depth = 1
    try:
        yield
    finally:
        _depth = 0
        for s, handler in previous.items():
            _signal.signal(s, handler)
        pending, _pending[:] = list(_pending), []
        if pending and reraise:
            if pending[0] == signal.SIGINT:
                raise KeyboardInterrupt
            raise Terminated()


@contextmanager
def signals_as_flag(active: bool = True):
    """SIGINT and SIGTERM only raise a flag (the list holds the signal) for the caller to
    poll, as a sweep driver does while it waits for its workers: raised asynchronously, they
    could land inside a finaliser of the pool and be swallowed there."""
    stop: list[int] = []
    if not active or threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda signum, frame: stop.append(signum))
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextmanager
def hangup_as_terminated():
    """SIGHUP (a closed terminal) raises :class:`Terminated` while the block runs, as
    SIGTERM does: for work whose children are in a process group of their own, which the
    terminal's hang-up no longer reaches (a rig script run per trial), so that ilcbench
    ends them."""
    if not hasattr(signal, "SIGHUP") or threading.current_thread() is not \
            threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGHUP, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGHUP, signal.SIG_DFL if previous is None else previous)

