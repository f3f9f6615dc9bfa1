"""The studies: one command each, ``python -m studies.NAME`` (``studies._cli`` is their shared
command-line layer)."""
import sys

from studies import _signals


def _interrupted_while_importing(exc_type, exc, tb, _default=sys.excepthook):
    """A Ctrl-C before a study's ``run_cli`` is in place (the seconds in which jax and the
    model's modules import; raised between two imports, ``studies._signals._defer``) prints one
    line, not a traceback; the process then ends by SIGINT, as Python ends it after a
    KeyboardInterrupt (a shell reads it as exit 130). Every other uncaught exception as before."""
    if issubclass(exc_type, KeyboardInterrupt):
        _signals.interrupt_seen()
        print("interrupted", file=sys.stderr)
    else:
        _default(exc_type, exc, tb)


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
