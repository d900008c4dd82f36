"""Interruption by SIGINT and SIGTERM, deferred to the next step of a run.

A run under `deferred_signals()` is never interrupted in the middle of something (an FMU
call, a file or recording write): the handler only notes the signal, and the loops call
`check()` between steps, which raises KeyboardInterrupt there. A second signal raises at once,
for a run stuck where no check comes. Without the handler, Ctrl-C raises KeyboardInterrupt
where it falls, and the loops treat it the same way.
"""

import signal
from contextlib import contextmanager

_pending: str | None = None


def _note(signum, frame) -> None:
    global _pending
    if _pending is not None:
        raise KeyboardInterrupt(f"{_pending}, then {signal.Signals(signum).name}")
    _pending = signal.Signals(signum).name


@contextmanager
def deferred_signals(restore: bool = True):
    """Within: SIGINT and SIGTERM are noted, acted on at the next `check()`. On leaving, a
    signal noted and not acted on is dropped (the run had ended), and with `restore` the
    handlers in place before come back; without, both signals are ignored from then on (for a
    process that ends after the run: Python's finalisation would otherwise reset them to their
    default, and a late signal would kill it with complete files but a misleading status)."""
    global _pending
    _pending = None
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    for number in previous:
        signal.signal(number, _note)
    try:
        yield
    finally:
        _pending = None  # acted on or not, it was this run's: the next one starts without it
        for number, handler in previous.items():
            signal.signal(number, handler if restore else signal.SIG_IGN)


def pending() -> str | None:
    """The name of the signal noted and not yet acted on, if any."""
    return _pending


def check() -> None:
    """Raise KeyboardInterrupt if a signal was noted."""
    if _pending is not None:
        raise KeyboardInterrupt(_pending)
