"""What the console commands start with: a Ctrl-C while they load gets the same one line and
exit code as one while they run (``cli.dispatch`` handles it from then on)."""
from __future__ import annotations

import os
import signal
import sys
import threading
from importlib import import_module

INTERRUPTED = 130   # the shell's code for a process stopped by Ctrl-C (128 + SIGINT)

REPRESS_S = 0.01    # a dropped interrupt is pressed again after this long (see _on_unraisable)

_interrupted = False


def _on_interrupt(signum, frame):
    global _interrupted
    if _interrupted:
        return      # already stopping: a second Ctrl-C cutting into the cleanup aborts native code
    _interrupted = True
    # and a second one is not even seen: the process is stopping, and no Python code has to
    # run for a later press to be ignored
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


def _on_unraisable(unraisable) -> None:
    """An interrupt raised where Python cannot pass it on (a weakref callback, a ``__del__``)
    is dropped with an "Exception ignored" message, and the command would run on to its end.
    Press it again instead, a moment later from a timer thread, so that it lands once the
    main thread is back in ordinary code."""
    global _interrupted
    if not (_interrupted and isinstance(unraisable.exc_value, KeyboardInterrupt)):
        sys.__unraisablehook__(unraisable)
        return
    _interrupted = False
    signal.signal(signal.SIGINT, _on_interrupt)
    again = threading.Timer(REPRESS_S, os.kill, (os.getpid(), signal.SIGINT))
    again.daemon = True
    again.start()


def interrupted() -> bool:
    """Whether Ctrl-C was pressed in this process. A library that catches the interrupt
    midway and raises something else (numpy, when it comes while numpy loads, raises an
    ImportError) still ends the command as interrupted."""
    return _interrupted


def run(prog: str, module: str) -> int:
    """Import ``module`` and return its ``main()``. The imports take a few hundred
    milliseconds, in which a Ctrl-C would otherwise end in a traceback."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:   # not where it is ignored
        signal.signal(signal.SIGINT, _on_interrupt)
        sys.unraisablehook = _on_unraisable
    try:
        return import_module(module).main()
    except BaseException:
        if not _interrupted:
            raise
        sys.stderr.write(f"{prog}: error: interrupted\n")
        return INTERRUPTED
    finally:
        # The command is over and has said how: a Ctrl-C while the interpreter shuts down
        # (which restores the default handler) must not turn that into a silent kill.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if _interrupted:
            # CPython takes a KeyboardInterrupt that leaves code run by exec() of a string
            # (dataclasses build their methods so, at import) for an unhandled one, caught or
            # not, and then kills the process with SIGINT at exit instead of exiting 130.
            # Running any string clears that mark.
            exec("pass")
