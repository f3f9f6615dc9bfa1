"""Peak resident memory of the analyser as N grows (chunks keep it flat).

    python -m benchmarks.memory [--sizes 10000 100000]

Runs ``python -m studies.worst_case`` as a child process per N and reads its peak RSS.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000])
    args = ap.parse_args()
    res = {}
    for n in args.sizes:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "studies.worst_case", "--samples", str(n), "--out", d],
                               capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(p.stderr.strip().splitlines()[-1])
            # children's peak RSS is cumulative-max over finished children: run sizes ascending
            rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            res[str(n)] = dict(peak_rss_mib=rss, wall_s=time.perf_counter() - t0)
    print(json.dumps(res))


if __name__ == "__main__":
    main()
