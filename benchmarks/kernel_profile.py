"""Per-kernel time of the two-rate loop's 1 ms substep on XLA's CPU backend (issue 12).

    python -m benchmarks.kernel_profile [--samples 128] [--periods 5] [--top 25]

Traces a few calls of one vmapped batch program (one host device, the first ``--periods``
control periods) with ``jax.profiler`` and reads the trace with ``xprof`` (an optional
dependency, ``pip install xprof``: XLA's CPU runtime records one event per executed kernel,
which its trace viewer exposes). The substep's kernels are those that ran calls x periods x
n_sub times. Prints one JSON line: the kernel count per substep, their summed time per
sample and substep, and the top kernels with the ops XLA fused into each (from the
optimised HLO; each round-nearest-even is one ``fastmath.sincos``). Tracing adds a fixed cost per kernel, so the shares
are what to read, not the absolute times.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import json
import os
import re
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)

from exjax import config as C  # noqa: E402
from exjax import montecarlo as mc  # noqa: E402
from exjax import simulate as sim  # noqa: E402


NOTABLE = {"round-nearest-even": "sincos", "transpose": "transpose", "log-plus-one": "softplus", "tanh": "tanh",
           "reduce": "reduce", "sqrt": "sqrt", "divide": "divide"}


def kernel_ops(hlo_text):
    """{kernel name: (ops fused into it, {notable op: count})} from the optimised HLO
    (a round-nearest-even is one ``fastmath.sincos`` evaluation)."""
    comps, cur = {}, None
    for line in hlo_text.splitlines():
        m = re.match(r"^(?:ENTRY )?(%[\w.\-]+) .*\{$", line)
        if m:
            cur = comps.setdefault(m.group(1), [])
            continue
        if line.startswith("}"):
            cur = None
        elif cur is not None:
            cur.append(line)
    out = {}
    for lines in comps.values():
        for line in lines:
            m, c = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = ", line), re.search(r"calls=(%[\w.\-]+)", line)
            if not m or not c or c.group(1) not in comps:
                continue
            ops = collections.Counter(o.group(1) for fl in comps[c.group(1)]
                                      if (o := re.search(r"= \S+ ([a-z][a-z\-]*)\(", fl)))
            work = sum(v for k, v in ops.items() if k not in ("parameter", "constant", "bitcast", "broadcast"))
            out[m.group(1)] = (work, {NOTABLE[k]: v for k, v in ops.items() if k in NOTABLE})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--periods", type=int, default=5)
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    try:
        from xprof.convert import raw_to_tool_data
    except ImportError:
        raise SystemExit("benchmarks.kernel_profile: needs xprof (pip install xprof)") from None
    cfg = C.Config(**C.TWO_RATE).validate()
    model = sim.build_model(cfg)
    spec = dataclasses.replace(sim.spec_of(cfg), n_steps=args.periods)
    key, idx = jax.random.key(0), jnp.arange(args.samples)
    f = jax.jit(jax.vmap(lambda i: mc.reduce_rollout(sim.rollout(model, mc.sample_one(model, cfg, key, i), spec))))
    compiled = f.lower(idx).compile()
    jax.block_until_ready(compiled(idx))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        for _ in range(args.calls):
            jax.block_until_ready(compiled(idx))
        jax.profiler.stop_trace()
        data, _ = raw_to_tool_data.xspace_to_tool_data(glob.glob(f"{d}/**/*.xplane.pb", recursive=True),
                                                       "trace_viewer", {})
    events = json.loads(data.decode() if isinstance(data, bytes) else data)["traceEvents"]
    count, dur = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith("end:"):
            count[e["name"]] += 1
            dur[e["name"]] += e.get("dur", 0.0)  # [us]
    n = args.calls * args.periods * spec.n_sub
    sub = {k: dur[k] / n for k in count if count[k] == n}  # us per substep, for the whole batch
    total = sum(sub.values())
    ops = kernel_ops(compiled.as_text())
    top = sorted(sub.items(), key=lambda t: -t[1])[: args.top]
    print(json.dumps(dict(
        what="per-kernel time of one 1 ms substep of the two-rate loop, traced (jax.profiler + xprof)",
        device=f"{len(jax.devices())} x {jax.devices()[0].device_kind}", samples=args.samples, periods=args.periods,
        kernels_per_substep=len(sub), traced_ns_per_sample_substep=1e3 * total / args.samples,
        top=[dict(kernel=k, share=v / total, ops=ops.get(k, (1, {}))[0], notable=ops.get(k, (1, {}))[1])
             for k, v in top],
        sincos_per_substep=sum(ops.get(k, (0, {}))[1].get("sincos", 0) for k in sub))))


if __name__ == "__main__":
    main()
