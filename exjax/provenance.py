"""Where a result came from: command line, config file, seed, date, versions, commit, devices.

Recorded in every study's summary.json under "provenance" when the run starts, so that a
report remade later (``python -m studies.report DIR``) names the run, not the remake.
"""
from __future__ import annotations

import datetime
import importlib.metadata
import pathlib
import platform
import shlex
import subprocess
import sys


def git_commit(where=None):
    """The checkout's commit (with "-dirty" when tracked files differ), or None outside git."""
    where = pathlib.Path(where or pathlib.Path(__file__).resolve().parent)
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=where,
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "") if head else None


def collect(study, argv=None, config_file=None, seed=None) -> dict:
    """The provenance of a run of ``python -m study`` with arguments argv (default
    sys.argv[1:]) starting now."""
    import jax

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        version = importlib.metadata.version("exjax")
    except importlib.metadata.PackageNotFoundError:
        version = "not installed"
    devs = jax.devices()
    return dict(command=" ".join(["python", "-m", study, *(shlex.quote(str(a)) for a in argv)]),
                config_file=str(config_file) if config_file else None,
                seed=seed,
                date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
                exjax_version=version,
                git_commit=git_commit(),
                jax_version=jax.__version__,
                devices=f"{len(devs)} x {devs[0].device_kind} ({devs[0].platform})",
                processes=jax.process_count(),
                python=platform.python_version(),
                host=platform.node())
