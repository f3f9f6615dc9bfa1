"""Shared command-line plumbing: one-line errors with exit status 2, device set-up."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
import time

from studies._signals import (RunSignals, checkpoint, exit_process, interrupt_seen,  # noqa: F401  (re-exported)
                              on_interrupt_say)


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


JOINTS = ("boom", "stick", "bucket")  # the order of every per-joint array

# the adversarial objectives (exjax.falsify.OBJECTIVES, tested equal), named here so that
# --help needs no JAX
OBJ_NAMES = ("boom", "stick", "bucket", "digging", "containment", "eta", "cost", "tube", "premise", "payload",
             "observer", "eta_profile", "edot_profile", "premise_observer_angle", "premise_observer_rate",
             "premise_depth", "premise_accel", "premise_mismatch", "premise_payload_cap")
# each objective's line in the reports' tables (tested: one for every name)
OBJECTIVE_TEXT = dict(boom="boom peak |e| [deg]", stick="stick peak |e| [deg]", bucket="bucket peak |e| [deg]",
                      digging="peak tip-path error [cm]",
                      containment="smallest containment margin (below 0: set lost the true state)",
                      eta="largest eta over its bound (above 1: outside Omega_eta)",
                      cost="largest realised cost over its bound (above 1: violated)",
                      tube="largest |e| or |e_dot| over the a-priori tube after 0.1 s (above 1: violated)",
                      premise="largest realised value over its stated premise (above 1: premise broken)",
                      payload="largest payload error over its premise per period (above 1: premise broken)",
                      observer="inner observer's |Kp eps0 + Kv eps1| over its noise-only bound (1-1.3 s)",
                      eta_profile="mean over steps and joints of log(|eta| over its bound)",
                      edot_profile="mean over steps and joints of log(true |e_dot| [rad/s])",
                      **{f"premise_{k}": f"largest {v} over its stated premise (above 1: broken)" for k, v in dict(
                          observer_angle="inner-observer angle error", observer_rate="inner-observer rate error",
                          depth="cut depth", accel="|a|").items()},
                      premise_mismatch="largest |a - qdd| over its bound M (above 1: broken)",
                      premise_payload_cap="largest payload over the |D^-1| grid's cap (above 1: broken)")


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (status 2) and every default shown in --help."""

    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*a, **kw)

    def error(self, message):  # argparse's own errors: one line, status 2
        raise CliError(message)


def check_out_dir(path):
    """The output directory can be made and written: checked before any compute, so a bad
    --out is a one-line error (status 2), not a traceback after the run."""
    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise CliError(f"--out {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write_test.{os.getpid()}"  # per process: several may check one --out at once
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CliError(f"--out {path} cannot be written: {e.strerror or e}") from None


def add_out_options(ap, study, resume=False):
    """--out and --force, with the never-overwrite-silently policy of ``output_dir``."""
    ap.add_argument("--out", type=pathlib.Path, default=None,
                    help=f"output directory; default: a new reports/{study}/<date>-<time>-<tag>/, with "
                         f"reports/{study}/latest pointing to the last finished run")
    ap.add_argument("--force", action="store_true", help="write into an existing non-empty --out (overwrites)")


def output_dir(args, study, tag="run"):
    """Where a run writes, checked before any compute.

    Runs never overwrite silently: without --out each run gets its own directory under
    reports/STUDY/ (``mark_latest`` points reports/STUDY/latest at it when it is done); an
    explicit --out that exists and holds files needs --force (or --resume, where the study
    has it: then --out defaults to reports/STUDY/latest)."""
    resume = getattr(args, "resume", False)
    if args.out is None and resume:
        latest = pathlib.Path("reports") / study / "latest"
        if not latest.exists():
            raise CliError(f"--resume without --out: no {latest} to resume")
        args.out = latest.resolve()
    if args.out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in tag)
        base = pathlib.Path("reports") / study / f"{stamp}-{safe}"
        out, k = base, 1
        while out.exists():
            k += 1
            out = base.with_name(f"{base.name}-{k}")
        args.out = out
    elif args.out.is_dir() and any(args.out.iterdir()) and not (args.force or resume):
        raise CliError(f"--out {args.out} is not empty: pass --force to overwrite it"
                       + (" or --resume to continue its run" if hasattr(args, "resume") else "")
                       + ", or leave --out out for a new directory")
    check_out_dir(args.out)
    return args.out


def mark_latest(out, study):
    """reports/STUDY/latest -> out, where out lies in reports/STUDY (a finished default run)."""
    root = pathlib.Path("reports") / study
    out = pathlib.Path(out)
    if out.resolve().parent != root.resolve():
        return
    link = root / "latest"
    tmp = root / ".latest.tmp"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(out.name, target_is_directory=True)
        tmp.replace(link)
    except OSError:  # no symlinks here (some file systems): say where the run is instead
        (root / "LATEST").write_text(out.name + "\n")


class Progress:
    """Progress of long work on stderr: a tqdm bar on a terminal, plain lines otherwise
    (logs, CI, pipes), at most one per ``every`` seconds and always the last."""

    def __init__(self, total, desc, unit="sample", every=5.0):
        self.total, self.desc, self.unit, self.every = total, desc, unit, every
        self.n, self._kept, self._last = 0, 0, -math.inf
        self._t0 = time.perf_counter()
        self._bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)

    def update(self, k=1, note="", kept=False):
        """k more done; ``kept``: found done already (a resumed run), not counted in the
        plain lines' rate (tqdm's bar, on a terminal, smooths its own rate over time)."""
        self.n += k
        self._kept += k if kept else 0
        if self._bar is not None:
            self._bar.update(k)
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            return
        now = time.perf_counter()
        if now - self._last >= self.every or self.n >= self.total:
            self._last = now
            rate = (self.n - self._kept) / max(now - self._t0, 1e-9)
            speed = ("nothing run yet" if rate == 0 else f"{rate:.3g} {self.unit}s/s" if rate >= 1
                     else f"{1 / rate:.3g} s per {self.unit}")
            print(f"[{self.desc}] {self.n}/{self.total} {self.unit}s, {speed}"
                  + (f", {note}" if note else ""), file=sys.stderr, flush=True)

    def write(self, line):
        """A line of its own (a finished run, say), above the bar on a terminal."""
        if self._bar is not None:
            self._bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def close(self):
        if self._bar is not None:
            self._bar.close()


def positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def nonneg_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def setup_host_devices():
    """On CPU, expose one XLA host device per core so the batch can be sharded (before jax import)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        # the cores this process may use (a Slurm task's, not the node's), where the OS says
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()


def enable_compile_cache():
    """JAX's persistent compilation cache: a second run of the same study skips XLA
    compilation. EXJAX_CACHE sets the folder; EXJAX_CACHE=off disables it."""
    import jax

    where = os.environ.get("EXJAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "exjax", "xla"))
    if where != "off":
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def check_writable(path):
    """One-line CliError unless the file ``path`` can be written (checked before minutes of
    work, not after: nothing computed is lost to a bad --out)."""
    if path is not None:
        try:
            with open(path, "a"):
                pass
        except OSError as e:
            raise CliError(f"--out {path}: cannot be written ({e.strerror})") from None


def run_cli(main, argv=None):
    """Run a study's main(argv): a CliError as one line and exit 2, an interrupt as one line and
    exit 130 (``studies._signals``: flagged, and raised again while lost)."""
    import signal
    import threading

    from studies import _signals

    def interrupted():
        interrupt_seen()
        print("interrupted" + (f": {_signals._hint[0]}" if _signals._hint[0] else ""), file=sys.stderr)
        return 130

    main_thread = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGINT)
    mine = main_thread and before in (signal.default_int_handler, _signals._on_interrupt)
    # SIGTERM (a batch system's time limit, kill) as Ctrl-C: the study keeps what it has finished
    term = main_thread and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    run = None

    def end():
        _signals._run[0] = None
        _signals.end_run(run)
        if mine:
            signal.signal(signal.SIGINT, before)
        if term:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)

    try:
        if not _signals.begin_run():  # an interrupt lost while the study's modules imported
            return interrupted()
        run = _signals._run[0]
        if mine:
            signal.signal(signal.SIGINT, _signals._on_interrupt)
        if term:
            signal.signal(signal.SIGTERM, _signals._on_interrupt)
        try:
            return main(argv)
        except CliError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:  # before a study's own handler (its run) is in place: no traceback
            return interrupted()
        finally:
            _signals._run[0] = None  # first, with no call before it: a repeat on its way is dropped
            end()
    except KeyboardInterrupt:  # a real Ctrl-C as it began or ended: the same, once more
        run = run or _signals._run[0]
        end()
        return interrupted()


def load_config(config_path=None, controller=None, gains_path=None, base=None):
    """Config from an optional TOML file and gains.json; one-line CliError on any problem.

    ``base`` (a dict of Config keys) is applied first, the file's keys on top of it.
    """
    from exjax.config import from_dict

    d = {}
    if config_path is not None:
        import tomllib

        try:
            d = tomllib.loads(config_path.read_text())
        except FileNotFoundError:
            raise CliError(f"config file not found: {config_path}") from None
        except OSError as e:  # a folder, no permission
            raise CliError(f"cannot read config file {config_path}: {e.strerror or e}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise CliError(f"malformed config file {config_path}: {e}") from None
        d = d.get("config", d)
    d = {**(base or {}), **d}
    if gains_path is not None:
        try:
            g = json.loads(gains_path.read_text())["gains"]
            d = {**d, **{k: list(g[k]) for k in ("kp", "kv", "p11", "p12", "p22", "r")}}
        except FileNotFoundError:
            raise CliError(f"gains file not found: {gains_path}") from None
        except OSError as e:
            raise CliError(f"cannot read gains file {gains_path}: {e.strerror or e}") from None
        except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as e:
            raise CliError(f"malformed gains file {gains_path}: {e!r}") from None
    try:
        cfg = from_dict(d)
        if controller:
            cfg = dataclasses.replace(cfg, controller=controller).validate()
    except (ValueError, TypeError) as e:
        raise CliError(f"bad configuration: {e}") from None
    return cfg
