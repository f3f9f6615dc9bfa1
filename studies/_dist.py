"""Multi-process runs on JAX's distributed runtime, shared by the studies that split their
work by index (``studies.worst_case``: chunks of samples; ``studies.falsify``: seeded
search runs). Process I of P takes the items i with i % P == I, writes them into one
--out folder that every process sees, and process 0 waits at a barrier and writes the
summary and report."""
from __future__ import annotations

from studies._cli import CliError, nonneg_int, positive_int


def add_options(ap, what: str):
    """--distributed, --coordinator, --num-processes, --process-id; ``what``: the items split."""
    g = ap.add_argument_group("multi-process runs on JAX's distributed runtime (README, Splitting a run)")
    g.add_argument("--distributed", action="store_true",
                   help=f"start jax.distributed: process I of P runs the {what} i with i %% P == I into --out (a "
                        "folder every process sees), process 0 waits for all and writes the summary and report; "
                        "without the three options below JAX takes them from the environment (Slurm, Open MPI)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordination service (implies --distributed)")
    g.add_argument("--num-processes", type=positive_int, default=None, metavar="P", help="number of processes")
    g.add_argument("--process-id", type=nonneg_int, default=None, metavar="I", help="this process's index, 0..P-1")


def check(args):
    """One-line errors for incomplete or inconsistent options; sets args.distributed."""
    given = [v is not None for v in (args.coordinator, args.num_processes, args.process_id)]
    if any(given) and not all(given):
        raise CliError("--coordinator, --num-processes and --process-id go together (or --distributed alone: "
                       "from the environment)")
    args.distributed = args.distributed or all(given)
    if all(given) and args.process_id >= args.num_processes:
        raise CliError(f"--process-id {args.process_id} is not below --num-processes {args.num_processes}")
    if args.distributed and args.out is None:
        raise CliError("--distributed needs --out DIR, one folder that every process sees")


def start(args):
    """(process index, process count): 0, 1 unless --distributed, else JAX's distributed
    runtime started (CPU collectives over gloo, for the barriers)."""
    if not args.distributed:
        return 0, 1
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        # the other processes wait at exit for process 0's summary, report and any adversarial search
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                                   shutdown_timeout_seconds=6 * 3600)
    except (ValueError, RuntimeError) as e:
        raise CliError(f"--distributed: JAX's distributed runtime did not start: {str(e).splitlines()[0]}") from None
    return jax.process_index(), jax.process_count()


def barrier(name, count):
    """Every process waits here for all the others (nothing to wait for in one process)."""
    if count > 1:
        from jax.experimental import multihost_utils

        try:
            multihost_utils.sync_global_devices(name)  # it also checks that every process names it alike
        except AssertionError:
            raise CliError(f"the processes disagree at '{name}': were they started with different arguments "
                           "(the configuration or an option the work depends on)?") from None


def from_process_0(value: float, count: int) -> float:
    """Process 0's value of a float, in every process (itself in one process)."""
    if count == 1:
        return value
    import numpy as np
    from jax.experimental import multihost_utils

    return float(np.asarray(multihost_utils.broadcast_one_to_all(np.float64(value))))
