"""Ctrl-C and SIGTERM for every study: flagged, raised, raised again when lost, and the
process's end after one (``run_cli`` in ``studies._cli`` installs them; ``import studies``
flags Ctrl-C before jax imports)."""
from __future__ import annotations

import os
import sys

_flagged = [False]  # an interrupt since run_cli started the study (its KeyboardInterrupt may have been lost)
_seen = [True]  # the last flagged interrupt reached an ``except KeyboardInterrupt`` (``interrupt_seen``)
_hint = [""]  # what run_cli says after "interrupted" (``on_interrupt_say``)
_repeater = [None]  # (thread or None, stop event, lock) while run_cli runs a study
REPEAT_S = 1.0  # a flagged interrupt not yet seen is raised again this often


def on_interrupt_say(text: str):
    """From here on, an interrupt that reaches run_cli prints "interrupted: <text>" (how to
    finish what is saved)."""
    _hint[0] = text


def interrupt_seen():
    """The first statement of every ``except KeyboardInterrupt`` that handles a study's
    interrupt (run_cli's, and a study's own that saves what is done): the flagged interrupt has
    arrived, so the repeater stops raising it."""
    _seen[0] = True


def _repeat(signum, stop, lock):
    import _thread

    while not stop.wait(REPEAT_S):
        with lock:  # never after run_cli has stopped the repeater
            if stop.is_set() or _seen[0]:
                return
            _thread.interrupt_main(signum)  # the main thread's handler for signum runs as for the signal


def _flag(signum):
    """Record an interrupt, and while run_cli runs a study, start the repeater: until the
    interrupt is seen by an ``except KeyboardInterrupt``, it is raised again every REPEAT_S
    seconds (a raise lost inside JAX's tracing, or held while a chunk is written, is not lost
    for good, in every study, with or without ``checkpoint`` calls)."""
    import threading

    _flagged[0], _seen[0] = True, False
    rep = _repeater[0]
    if rep is not None and rep[0] is None:
        thread = threading.Thread(target=_repeat, args=(signum, *rep[1:]), name="exjax-interrupt", daemon=True)
        _repeater[0] = (thread, *rep[1:])
        thread.start()


def _on_interrupt(signum, frame):
    """Ctrl-C before a study's own handler: flagged, then raised. The raise can be lost: JAX's
    tracing runs bare ``except:`` clauses for every dimension and argument (``core.is_constant_dim``,
    ``api._is_ref``), which swallow it silently, and raised inside a garbage-collector callback
    (JAX's ``_xla_gc_callback``, jax-ml/jax#18246) it is printed and dropped; a CI run went on
    through its build and run (session 32). The flag cannot be lost: ``checkpoint`` raises it
    again between stages, and the repeater (``_flag``) every REPEAT_S seconds until it is seen."""
    _flag(signum)
    raise KeyboardInterrupt


def flag_interrupts():
    """Ctrl-C flagged (``_on_interrupt``) from now on, where it would raise KeyboardInterrupt
    (Python's handler, in the main thread); ``import studies`` calls it."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_interrupt)


def checkpoint():
    """Raise KeyboardInterrupt if an interrupt was flagged whose own raise was lost."""
    if _flagged[0]:
        raise KeyboardInterrupt


class RunSignals:
    """SIGTERM, and Ctrl-C unless ignored, during a study's run (``install`` ... ``restore``):
    raised as KeyboardInterrupt at once, or, while ``saving`` (a chunk being written), held
    until the next ``checkpoint``; flagged either way, so one whose raise was lost is raised by
    the next ``checkpoint``. ``restore`` puts back the handlers of before."""

    saving = False
    _old = None

    def _handler(self, signum, frame):
        _flag(signum)
        if not self.saving:
            raise KeyboardInterrupt

    def install(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGTERM, self._handler), signal.getsignal(signal.SIGINT)
            if self._old[1] in (signal.default_int_handler, _on_interrupt):  # an ignored SIGINT stays ignored
                signal.signal(signal.SIGINT, self._handler)
        return self

    def restore(self):
        import signal

        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old[0])
            signal.signal(signal.SIGINT, self._old[1])


def exit_process(rc):
    """A study's ``__main__``: sys.exit(rc), but after an interrupt (rc 130) stdout and stderr are
    flushed and the process ends at once (``os._exit``). After a KeyboardInterrupt inside JAX's
    tracing or compilation the interpreter's teardown crashed with SIGSEGV (exit -11) in 9 of 29
    interrupted builds here (session 32), and a compilation in progress on another thread need
    not be waited for (it kept an interrupted run alive for up to 17 s, session 26). Every file
    a study keeps is closed before it returns 130."""
    if rc == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(rc)
