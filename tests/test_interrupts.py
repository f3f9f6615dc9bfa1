"""Ctrl-C and SIGTERM: exit 130, one line, the saved chunks kept, and interrupts that JAX or the
garbage collector drop raised again."""
import json
import pathlib

import jax
import numpy as np
import pytest

from conftest import LITERAL, run_worst_case as run


def test_sigterm_while_a_chunk_is_written_waits_for_it(tmp_path, monkeypatch, capsys):
    """A SIGTERM that lands inside the chunk's np.savez stops the run after the chunk is
    saved: exit 130 and the resume message, not a traceback from a half-closed zip (seen in
    CI, session 14), and the chunk written whole."""
    import os
    import signal

    save = np.savez
    sent = []

    def savez_with_term(*a, **k):
        if not sent:
            sent.append(1)
            os.kill(os.getpid(), signal.SIGTERM)
        return save(*a, **k)

    monkeypatch.setattr(np, "savez", savez_with_term)
    out = tmp_path / "o"
    # seed 3 and chunks of 4: test_worst_case.py's ``four`` program (the persistent cache), reused below
    assert run(["--samples", 8, "--chunk", 4, "--seed", 3, "--config", LITERAL, "--integration-check", 0,
                "--out", out]) == 130
    assert "rerun with --resume" in capsys.readouterr().err
    chunks = list((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 1 and len(np.load(chunks[0])["index"]) == 4


def _signal_when(cmd, env, ready, sig, poll_s, delay_s=0.0):
    """Start ``cmd`` in the repository, send ``sig`` ``delay_s`` after ``ready()`` holds (or after
    120 s, or when it has ended), and return (exit code, stderr)."""
    import subprocess
    import time

    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         cwd=pathlib.Path(__file__).parents[1])
    try:
        deadline = time.time() + 120
        while not ready() and time.time() < deadline and p.poll() is None:
            time.sleep(poll_s)
        time.sleep(delay_s)
        p.send_signal(sig)
        err = p.communicate(timeout=60)[1]
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, err


def test_sigterm_keeps_the_saved_chunks_and_resume_finishes(tmp_path):
    """SIGTERM (a batch system's time limit) stops a run like Ctrl-C: exit 130, the saved
    chunks kept, a message naming --resume; the resumed run covers every sample."""
    import os
    import signal
    import sys

    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "studies.worst_case", "--samples", "400", "--chunk", "4", "--seed", "3",
           "--config", str(LITERAL), "--integration-check", "0", "--out", str(out)]
    # this process's devices and four's seed and chunk (test_worst_case.py): the batch program is the one
    # compiled above, found in the persistent cache (the seed's key is a constant of the program: with another
    # seed it was compiled again)
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={len(jax.local_devices())}")
    rc, err = _signal_when(cmd, env, lambda: len(list((out / "chunks").glob("chunk_*.npz"))) >= 2, signal.SIGTERM, 0.2)
    assert rc == 130, err[-500:]
    assert "rerun with --resume" in err
    kept = len(list((out / "chunks").glob("chunk_*.npz")))
    assert 2 <= kept < 100 and not (out / "summary.json").exists()
    assert run(["--samples", 400, "--chunk", 4, "--seed", 3, "--config", LITERAL, "--integration-check", 0,
                "--out", out, "--resume"]) == 0  # the program above, reused in this process
    assert json.loads((out / "summary.json").read_text())["samples"] == 400


@pytest.mark.parametrize("delay_s", [0.0, 1.5])
def test_ctrl_c_during_the_build_exits_130_without_a_traceback(tmp_path, delay_s):
    """Ctrl-C before the run's own handler is in place (the model's build, the compilations)
    gets one line and exit 130, not a traceback (it was KeyboardInterrupt's, exit -2). The
    signal is sent once the run's chunk folder is written, just before the build, and again
    1.5 s into it: there, before ``_cli.exit_process``, the interpreter's teardown after the
    interrupt crashed with SIGSEGV in about a third of the tries (exit -11, session 32)."""
    import os
    import signal
    import sys

    out = tmp_path / "o"
    argv = ["worst_case", "--samples", "4", "--config", str(LITERAL), "--out", str(out)]
    # Python's own Ctrl-C handler in the child even where this process ignores SIGINT (a background job)
    cmd = [sys.executable, "-c", "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           f"sys.argv = {argv!r}; runpy.run_module('studies.worst_case', run_name='__main__')"]
    rc, err = _signal_when(cmd, dict(os.environ, EXJAX_CACHE="off"), (out / "chunks" / "meta.json").exists,
                           signal.SIGINT, 0.05, delay_s)
    assert rc == 130, err[-500:]
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted"), err[-500:]


def test_an_interrupt_lost_in_a_gc_callback_is_raised_at_the_next_checkpoint(capsys, monkeypatch):
    """A KeyboardInterrupt can be lost before the study sees it: JAX's tracing swallows it in bare
    ``except:`` clauses, and one raised inside a garbage-collector callback (JAX's
    ``_xla_gc_callback`` runs at every collection) is printed and dropped (jax-ml/jax#18246); in a
    CI run (session 32) the study went on through its build and run and the Ctrl-C test timed
    out. This reproduces the second way. run_cli's handler flags the interrupt before raising it,
    so the study's next ``checkpoint`` raises it: exit 130, and nothing after the checkpoint runs."""
    import gc
    import signal
    import sys
    import threading

    from studies import _cli

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")

    def lossy(phase, info):
        if phase == "start":
            signal.raise_signal(signal.SIGINT)  # its handler runs here, inside the callback

    reached, dropped = [], []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))

    def study(argv):
        gc.callbacks.append(lossy)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(lossy)
        reached.append("past the lost interrupt")  # where the CI run went on
        _cli.checkpoint()
        reached.append("past the checkpoint")
        return 0

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert _cli.run_cli(study, []) == 130
    finally:
        signal.signal(signal.SIGINT, old)
    assert dropped == [KeyboardInterrupt] and reached == ["past the lost interrupt"]  # dropped, then raised
    assert capsys.readouterr().err.startswith("interrupted")
    assert signal.getsignal(signal.SIGINT) is old  # run_cli restored the handler


def _busy(seconds):
    """Work in Python for ``seconds`` (a repeat can land in it, as in a study's loop)."""
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(0.01)


def _lose_a_ctrl_c():
    """Ctrl-C, its KeyboardInterrupt swallowed by a bare ``except``, as JAX's tracing does."""
    import signal

    try:
        signal.raise_signal(signal.SIGINT)
    except:  # noqa: E722
        pass


def test_a_lost_interrupt_is_raised_again_in_a_study_without_checkpoints(capsys):
    """Most studies call no ``checkpoint``: an interrupt whose raise was swallowed (here by a bare
    ``except``, as JAX's tracing does) is raised again by run_cli's repeater within REPEAT_S
    seconds until an ``except KeyboardInterrupt`` sees it. Without the repeater this study runs
    its 10 s and returns 0. A study that sees its interrupt (``interrupt_seen``) and goes on to
    save its work is not interrupted again."""
    import signal
    import threading
    import time

    from studies import _cli, _signals

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    reached = []

    def lossy(argv):
        _lose_a_ctrl_c()
        reached.append("past the lost interrupt")
        _busy(10.0)
        reached.append("finished")
        return 0

    def saving(argv):
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            _cli.interrupt_seen()
            _busy(2.5 * _signals.REPEAT_S)  # writing what is done
            reached.append("saved")
        return 130

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        t0 = time.monotonic()
        assert _cli.run_cli(lossy, []) == 130
        took = time.monotonic() - t0
        assert _cli.run_cli(saving, []) == 130
    finally:
        signal.signal(signal.SIGINT, old)
    assert reached == ["past the lost interrupt", "saved"] and took < 3 * _signals.REPEAT_S
    assert capsys.readouterr().err.strip() == "interrupted"
    time.sleep(_signals.REPEAT_S + 0.3)  # the repeaters stop when run_cli returns
    assert not [t for t in threading.enumerate() if t.name == "exjax-interrupt" and t.is_alive()]


def test_an_interrupt_lost_while_the_study_imported_ends_it_before_it_starts(capsys):
    """``import studies`` flags Ctrl-C before jax imports (``_signals.flag_interrupts``: checked in
    a fresh interpreter); one whose raise Python then dropped (in jax's garbage-collector callback:
    a study ran to its end in 2 of 10 tries 0.5-0.8 s after its start, session 33) ends the study in
    run_cli, before it runs. A Ctrl-C that someone else handled (a REPL, a notebook) does not."""
    import signal
    import subprocess
    import sys
    import types

    import studies
    from studies import _cli, _signals

    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); import studies; "
            "assert signal.getsignal(signal.SIGINT) is studies._signals._on_interrupt")
    root = pathlib.Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True).returncode == 0
    ran = []
    _signals._arrived(signal.SIGINT)  # what _on_interrupt does before its raise, here dropped:
    studies._flagged_interrupt_unraisable(types.SimpleNamespace(exc_type=KeyboardInterrupt))
    assert capsys.readouterr().err == ""  # no traceback printed for it
    assert _cli.run_cli(lambda argv: ran.append(1) or 0, []) == 130
    assert ran == [] and capsys.readouterr().err.strip() == "interrupted"
    assert _cli.run_cli(lambda argv: ran.append(1) or 0, []) == 0 and ran == [1]  # the next study runs
    _signals._arrived(signal.SIGINT)  # raised and handled elsewhere: flagged, not dropped
    assert _cli.run_cli(lambda argv: ran.append(2) or 0, []) == 0 and ran == [1, 2]


def test_an_interrupt_while_an_extension_imports_is_raised_after_it(monkeypatch):
    """Ctrl-C while a module imports is flagged and raised once no import runs: raised inside
    jaxlib's initialiser it aborted the process (std::terminate, exit -6), inside numpy's it became
    an ImportError with a traceback (session 33, SIGINT 0.1-0.15 s into a study). A stand-in
    module marked as initialising, as importlib marks one."""
    import signal
    import sys
    import threading
    import time
    import types

    from studies import _signals

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    spec = types.SimpleNamespace(_initializing=True)
    monkeypatch.setitem(sys.modules, "exjax_stand_in_ext", types.SimpleNamespace(__spec__=spec))
    old = signal.signal(signal.SIGINT, _signals._on_interrupt)
    try:
        try:
            _signals._on_interrupt(signal.SIGINT, None)  # the signal, during the import: not raised
        except KeyboardInterrupt:
            pytest.fail("raised during the extension's import")
        assert _signals._flagged[0] and _signals._deferred[0]
        raised = None
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < 3.0:
                time.sleep(0.01)
                if time.monotonic() - t0 > 0.3:
                    spec._initializing = False  # the import finishes
        except KeyboardInterrupt:
            raised = time.monotonic() - t0
    finally:
        _signals._deferred[0] = False  # cancel a raise still waiting (a failure above): it would stop pytest
        spec._initializing = False
        if _signals._deferred[1] is not None:
            _signals._deferred[1].join(timeout=5.0)
        signal.signal(signal.SIGINT, old)
        _signals.end_run(None)
    assert raised is not None and 0.3 <= raised < 1.5


def test_the_repeater_never_outlives_run_cli_nor_cuts_a_cleanup(capsys, monkeypatch):
    """Races of the repeater (found in review, session 33), each window widened by a repeater
    that takes 0.3 s inside its lock before its call reaches the main thread: (i) a study that
    swallowed its interrupt returns while a repeat is on its way: nothing reaches run_cli's
    caller, and the handler and the state are restored; (ii) a study that sees its interrupt
    (``interrupt_seen``) and saves for 0.5 s is not cut short by a repeat sent just before; (iii)
    a second Ctrl-C lost during that saving is raised again (the repeater runs until run_cli ends)."""
    import _thread
    import signal
    import threading
    import time

    from studies import _cli, _signals

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    real = _thread.interrupt_main
    monkeypatch.setattr(_thread, "interrupt_main", lambda signum: (time.sleep(0.3), real(signum)))
    done = []

    def lost(argv):
        _lose_a_ctrl_c()
        _busy(1.1)  # returns while the repeat is on its way (1.0-1.3 s)
        return 0

    def cleanup(argv, second=False, save_s=0.5):
        try:
            _lose_a_ctrl_c()
            _busy(1.1)
            _cli.checkpoint()  # worst_case's shape: raised here, seen, then its work saved
        except KeyboardInterrupt:
            _cli.interrupt_seen()
            _busy(save_s)
            done.append("saved")
            if second:
                _lose_a_ctrl_c()
                _busy(8.0)
                done.append("ran on")
            return 130

    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        rc = _cli.run_cli(lost, [])
        _busy(1.0)  # a repeat that outlived run_cli would raise here, in its caller
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler and _signals._run[0] is None
        assert _cli.run_cli(cleanup, []) == 130 and done == ["saved"]
        t0 = time.monotonic()
        # saving past the repeater's tick at 2 s, where it sees the first one seen (it must run on)
        assert _cli.run_cli(lambda argv: cleanup(argv, second=True, save_s=1.5), []) == 130
        took = time.monotonic() - t0  # the second at 2.6 s, repeated at the tick at 3 s (+ 0.3)
    finally:
        signal.signal(signal.SIGINT, old)
    assert rc in (0, 130) and done == ["saved", "saved"] and took < 6.0


def test_sigterm_ends_any_study_as_ctrl_c_does(capsys):
    """SIGTERM (a batch system's time limit) reaches every study as Ctrl-C does, so one that saves
    its finished work on KeyboardInterrupt (falsify, tune) does so on SIGTERM too: one line, exit
    130, and SIGTERM's default action back afterwards."""
    import signal
    import threading

    from studies import _cli

    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can only be set from the main thread")
    saved = []

    def study(argv):
        try:
            signal.raise_signal(signal.SIGTERM)
        except KeyboardInterrupt:
            _cli.interrupt_seen()
            saved.append("finished entries written")
            return 130
        return 0

    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        assert _cli.run_cli(study, []) == 130 and saved == ["finished entries written"]
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, old)


def test_an_interrupt_after_the_run_says_how_to_finish(capsys):
    """An interrupt after worst_case's chunks are all saved (the summary, the searches, the
    report) names --resume, which finishes from the saved chunks; a new study starts silent."""
    from studies import _cli

    def study(argv):
        _cli.on_interrupt_say("every sample is saved in D; rerun with --resume --out D for the summary")
        raise KeyboardInterrupt

    assert _cli.run_cli(study, []) == 130
    assert capsys.readouterr().err.strip() == \
        "interrupted: every sample is saved in D; rerun with --resume --out D for the summary"

    def other(argv):
        raise KeyboardInterrupt

    assert _cli.run_cli(other, []) == 130
    assert capsys.readouterr().err.strip() == "interrupted"
