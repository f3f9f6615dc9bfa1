"""The studies: one command each, ``python -m studies.NAME`` (``studies._cli`` is their shared
command-line layer)."""
import sys

from studies import _signals


_said = [False]


def _by_interrupt(exc) -> bool:
    """The exception is a KeyboardInterrupt, or was raised while handling one."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _interrupted_while_importing(exc_type, exc, tb, _default=sys.excepthook):
    """A Ctrl-C before a study's ``run_cli`` is in place (the seconds in which jax and the
    model's modules import) prints one line, not a traceback, and the process ends by SIGINT, as
    Python ends it after a KeyboardInterrupt (a shell reads it as exit 130). So does an ImportError
    after a flagged Ctrl-C that was never seen: an extension whose initialisation the interrupt
    broke raises one without it in its chain (numpy's multiarray, then jaxlib's, 0.1 s into a
    study). Every other uncaught exception as before."""
    flagged = _signals._flagged[0] and not _signals._seen[0]
    if not (_by_interrupt(exc) or (flagged and issubclass(exc_type, ImportError))):
        _default(exc_type, exc, tb)
        return
    if not _said[0]:  # numpy prints the KeyboardInterrupt that broke its import through this hook
        print("interrupted", file=sys.stderr)
        _said[0] = True
    if not issubclass(exc_type, KeyboardInterrupt):  # Python itself would exit 1 after this one
        import os
        import signal

        sys.stderr.flush()
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)


def _flagged_interrupt_unraisable(unraisable, _default=sys.unraisablehook):
    """A flagged Ctrl-C raised where Python can only drop it (JAX's garbage-collector callback,
    jax-ml/jax#18246) is not printed as a traceback: run_cli, ``checkpoint`` or the repeater
    raises it again (``studies._signals``). Everything else is printed as before."""
    if issubclass(unraisable.exc_type, KeyboardInterrupt) and _signals._flagged[0]:
        _signals.dropped()
    else:
        _default(unraisable)


sys.excepthook = _interrupted_while_importing
sys.unraisablehook = _flagged_interrupt_unraisable
# Ctrl-C is flagged from here on, before jax imports: raised inside the garbage-collector callback
# that importing jax installs, it was dropped, and the study ran to its end (session 33, 2 of 10
# tries 0.5-0.8 s after the start); run_cli then sees the flag and ends the study at once.
_signals.flag_interrupts()
