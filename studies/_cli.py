"""Shared command-line plumbing: one-line errors with exit status 2, device set-up."""
from __future__ import annotations

import argparse
import os
import sys


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


# the adversarial objectives (exjax.falsify.OBJECTIVES, tested equal), named here so that
# --help needs no JAX
OBJ_NAMES = ("boom", "stick", "bucket", "digging", "containment", "eta", "cost", "tube", "premise", "observer")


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
    import pathlib

    path = pathlib.Path(path)
    if path.exists() and not path.is_dir():
        raise CliError(f"--out {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise CliError(f"--out {path} cannot be written: {e.strerror or e}") from None


def positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def setup_host_devices():
    """On CPU, expose one XLA host device per core so the batch can be sharded (before jax import)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


def enable_compile_cache():
    """JAX's persistent compilation cache: a second run of the same study skips XLA
    compilation. EXJAX_CACHE sets the folder; EXJAX_CACHE=off disables it."""
    import jax

    where = os.environ.get("EXJAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "exjax", "xla"))
    if where != "off":
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def run_cli(main, argv=None):
    try:
        return main(argv)
    except CliError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
