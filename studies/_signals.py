"""Ctrl-C and SIGTERM for every study: flagged, raised, raised again when lost, and the
process's end after one (``run_cli`` in ``studies._cli`` installs them; ``import studies``
flags Ctrl-C before jax imports)."""
from __future__ import annotations

import os
import sys

_flagged = [False]  # an interrupt since run_cli started the study (its KeyboardInterrupt may have been lost)
_seen = [True]  # the last flagged interrupt reached an ``except KeyboardInterrupt`` (``interrupt_seen``)
_dropped = [False]  # a flagged KeyboardInterrupt that Python dropped (``dropped``: studies/__init__.py)
_hint = [""]  # what run_cli says after "interrupted" (``on_interrupt_say``)
_run = [None]  # while run_cli runs a study: [stop event, lock, repeater thread or None]
_token = [False]  # the repeater's call of the main thread's handler is pending (not a real signal)
REPEAT_S = 1.0  # a flagged interrupt not yet seen is raised again this often


def on_interrupt_say(text: str):
    """From here on, an interrupt that reaches run_cli prints "interrupted: <text>" (how to
    finish what is saved)."""
    _hint[0] = text


def interrupt_seen():
    """The first statement of every ``except KeyboardInterrupt`` that handles a study's
    interrupt (run_cli's, and a study's own that saves what is done): the flagged interrupt has
    arrived, so the repeater stops raising it (a repeat already on its way is dropped by the
    handler, which decides in the main thread: ``_arrived``)."""
    _seen[0] = True


def dropped():
    """Python dropped a KeyboardInterrupt that ``_on_interrupt`` flagged (it was raised where it can
    only be printed: jax's garbage-collector callback, jax-ml/jax#18246). Within a run the repeater
    raises it again; otherwise (while the study's modules import) run_cli does not start the study."""
    _dropped[0] = True


def _ours(handler) -> bool:
    return getattr(handler, "__func__", handler) in (_on_interrupt, RunSignals._handler)


def _repeat(signum, run):
    import _thread
    import signal

    stop, lock = run[0], run[1]
    while not stop.wait(REPEAT_S):
        with lock:  # never after run_cli has stopped the repeater
            if stop.is_set():
                return
            if _seen[0]:
                continue
            # SIGINT unless it is ignored (a background job): then the signal that came (SIGTERM)
            sig = signal.SIGINT if _ours(signal.getsignal(signal.SIGINT)) else signum
            if _ours(signal.getsignal(sig)):  # never Python's own or a default action
                _token[0] = True
                _thread.interrupt_main(sig)  # the main thread's handler for sig runs as for the signal


def _arrived(signum) -> bool:
    """In a handler, in the main thread: False for a repeat that is no longer wanted (its interrupt
    seen, or run_cli ending, since the repeater called); else the interrupt is flagged (a real
    one; while run_cli runs a study, the repeater starts) and True: raise it."""
    import threading

    if _token[0]:
        _token[0] = False
        if _seen[0] or _run[0] is None:
            return False
    _flagged[0], _seen[0] = True, False
    run = _run[0]
    if run is not None and run[2] is None:
        run[2] = threading.Thread(target=_repeat, args=(signum, run), name="exjax-interrupt", daemon=True)
        run[2].start()
    return True


_deferred = [False, None]  # a raise waits for an import to finish: [pending, its thread]


def _initialising() -> bool:
    """A module is being imported (importlib marks its spec ``_initializing`` while it executes, as
    it does for its "partially initialized module" errors): raised inside an extension's
    initialiser, a KeyboardInterrupt aborted the process (jaxlib's: std::terminate, exit -6) or
    broke the import (numpy's: an ImportError and its traceback), session 33."""
    return any(getattr(getattr(m, "__spec__", None), "_initializing", False) for m in list(sys.modules.values()))


def _defer(signum):
    """Raise the flagged interrupt once no import is running (a thread, then the main thread's
    handler, as the repeater does); ``end_run`` or a test cancels a pending one."""
    import threading
    import time

    def wait():
        import _thread

        while _initialising() and _deferred[0]:
            time.sleep(0.02)
        if _deferred[0]:
            _deferred[0] = False
            _thread.interrupt_main(signum)

    _deferred[0] = True
    _deferred[1] = threading.Thread(target=wait, name="exjax-interrupt-import", daemon=True)
    _deferred[1].start()


def _on_interrupt(signum, frame):
    """Ctrl-C (and, while run_cli runs a study, SIGTERM) before a study's own handler: flagged,
    then raised. The raise can be lost: JAX's tracing runs bare ``except:`` clauses for every
    dimension and argument (``core.is_constant_dim``, ``api._is_ref``), which swallow it silently,
    and raised inside a garbage-collector callback (JAX's ``_xla_gc_callback``, jax-ml/jax#18246)
    it is printed and dropped; a CI run went on through its build and run (session 32). The flag
    cannot be lost: ``checkpoint`` raises it again between stages, and while run_cli runs a study
    the repeater raises it every REPEAT_S seconds until an ``except KeyboardInterrupt`` sees it
    (``interrupt_seen``)."""
    again = _deferred[0]
    if _arrived(signum):
        if _initialising() and not again:  # raised after the import (a second Ctrl-C: at once)
            _defer(signum)
            return
        _deferred[0] = False
        raise KeyboardInterrupt


_runs = [0]  # run_cli calls in this process


def begin_run() -> bool:
    """run_cli, before the study: False (the study is then not run) if an interrupt was dropped by
    Python since the last study, or flagged and never seen before the process's first study (while
    its modules imported: a raise swallowed there is lost silently); else the state of this run,
    and True. (Interactively, a Ctrl-C handled before the first run_cli ends that one: a nuisance
    the command line cannot tell from a lost interrupt.)"""
    import threading

    first, _runs[0] = _runs[0] == 0, _runs[0] + 1
    if _dropped[0] or (first and _flagged[0] and not _seen[0]):
        _dropped[0], _flagged[0], _seen[0] = False, False, True
        return False
    _flagged[0], _seen[0], _hint[0], _token[0] = False, True, "", False
    if threading.current_thread() is threading.main_thread():  # the repeater can only interrupt it
        _run[0] = [threading.Event(), threading.Lock(), None]
    return True


def end_run(run):
    """run_cli, after the study (``run``: what ``_run`` held; idempotent): the repeater stopped under
    its lock, so no repeat comes after this, and the flags reset (one the study swallowed and outran
    is not the next study's)."""
    if run is not None:
        with run[1]:
            run[0].set()
    _flagged[0], _seen[0], _dropped[0], _deferred[0] = False, True, False, False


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
        if _arrived(signum) and not self.saving:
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
