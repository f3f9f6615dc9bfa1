"""Merge the shards of a worst-case run (``studies.worst_case --shard I/P``) into one summary
and report, without a coordinator (say, the tasks of a Slurm array).

    python -m studies.merge SHARD_DIR [SHARD_DIR ...] [--out DIR [--force]]

The shards must come from one command line (same configuration, seed, N, chunk and
dtype: their hashes agree) and together hold every chunk exactly once. Their chunk files
are copied into DIR/chunks, and the run is finished there as ``studies.worst_case
--resume`` would finish it: every sample depends only on the seed and its index, so the
summary is the one a single run gives.
"""
from __future__ import annotations

import json
import pathlib
import shutil

from studies._cli import CliError, Parser, add_out_options, output_dir, run_cli


def read_shards(dirs):
    """The shards' records, checked to be one run's complete and disjoint parts."""
    shards = []
    for d in dirs:
        f = pathlib.Path(d) / "shard.json"
        try:
            shards.append((pathlib.Path(d), json.loads(f.read_text())))
        except (FileNotFoundError, NotADirectoryError):
            raise CliError(f"{d}: no shard.json (not a studies.worst_case --shard output)") from None
        except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
            raise CliError(f"{f}: unreadable ({e})") from None
    first = shards[0][1]
    for d, s in shards[1:]:
        for key in ("hash", "samples", "chunk", "argv"):
            if s[key] != first[key]:
                raise CliError(f"{d} belongs to another run than {shards[0][0]} (its {key} differs)")
    p = first["shard"][1]
    got = sorted(s["shard"][0] for _, s in shards)
    if got != list(range(p)) or any(s["shard"][1] != p for _, s in shards):
        raise CliError(f"need shards 0..{p - 1} of {p} exactly once, got {got}")
    for d, s in shards:
        for name in s["chunks"]:
            if not (d / "chunks" / name).exists():
                raise CliError(f"{d}: chunk {name} is missing (an unfinished shard?)")
    return shards


def main(argv=None):
    ap = Parser(prog="python -m studies.merge", description=__doc__.splitlines()[0])
    ap.add_argument("shards", nargs="+", type=pathlib.Path, help="the shards' output folders")
    add_out_options(ap, "worst_case")
    args = ap.parse_args(argv)
    shards = read_shards(args.shards)
    first = shards[0][1]
    out = output_dir(args, "worst_case", f"merged-{len(shards)}-shards")
    chunk_dir = out / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    for f in chunk_dir.glob("chunk_*"):
        f.unlink()
    for d, s in shards:
        for name in s["chunks"]:
            shutil.copy2(d / "chunks" / name, chunk_dir / name)
    shutil.copy2(shards[0][0] / "chunks" / "meta.json", chunk_dir / "meta.json")
    from studies import worst_case

    (out / "shards.json").write_text(json.dumps([dict(dir=str(d), shard=s["shard"], run_s=s["run_s"],
                                                      provenance=s["provenance"]) for d, s in shards], indent=1))
    return worst_case.main([*first["argv"], "--out", str(out), "--resume"])


if __name__ == "__main__":
    from studies._cli import exit_process

    exit_process(run_cli(main))
