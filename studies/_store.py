"""The per-sample arrays of a worst-case run on disk.

A run keeps them as ``DIR/samples/KEY.npy``, one NumPy file per array with the samples
along the first axis. ``load_samples`` maps them into memory (``mmap_mode="r"``), so a
million-sample run opens at once and a reader reads only the arrays it uses; any
``.npy`` reader (NumPy, or ``np.lib.format`` offsets from C) reads them. ``merge_chunks``
writes them from the chunk files one chunk at a time, so the merge never holds more
than one chunk beside the output files: its memory does not grow with N.

Folders written before this layout hold one ``samples.npz``; ``load_samples`` reads it
too (into memory).
"""
from __future__ import annotations

import pathlib
import shutil

import numpy as np

FOLDER = "samples"
STEPMAX = "stepmax_"  # per-chunk maxima over samples at each control step: reduced, not stored per sample
STEPARG = "stepargmax_"  # and the index of the sample that attains each (for the constructed noise)


class ChunkError(ValueError):
    """The chunk files do not make one run's samples 0..N-1 exactly once."""


def has_samples(out_dir) -> bool:
    out_dir = pathlib.Path(out_dir)
    return (out_dir / FOLDER).is_dir() or (out_dir / "samples.npz").exists()


def load_samples(out_dir, mmap: bool = True) -> dict:
    """{key: array} of a run's per-sample results, memory-mapped read-only where ``mmap``."""
    out_dir = pathlib.Path(out_dir)
    folder = out_dir / FOLDER
    if folder.is_dir():
        return {f.stem: np.load(f, mmap_mode="r" if mmap else None) for f in sorted(folder.glob("*.npy"))}
    with np.load(out_dir / "samples.npz") as z:  # the older layout (FileNotFoundError if neither)
        return {k: z[k] for k in z.files}


def merge_chunks(chunk_files, out_dir, n: int, require=()):
    """Write the chunks' per-sample arrays to ``out_dir/samples/`` in index order.

    Returns (samples, stepmax): the written arrays, memory-mapped, and each step-maxima
    array reduced over the chunks. ``require``: arrays every chunk must hold (checked
    before anything is written). The files are written into ``samples.partial`` and
    renamed at the end, so an interrupted or refused merge leaves no half-written folder."""
    out_dir = pathlib.Path(out_dir)
    spans = []
    for f in chunk_files:
        with np.load(f) as z:
            idx = z["index"]
        if idx.size == 0 or np.any(np.diff(idx) != 1):
            raise ChunkError(f"{f.name}: its sample indices are not one consecutive span")
        spans.append((int(idx[0]), int(idx[-1]) + 1, f))
    spans.sort(key=lambda s: s[0])
    if not spans or spans[0][0] != 0 or spans[-1][1] != n or any(a[1] != b[0] for a, b in zip(spans, spans[1:])):
        raise ChunkError("finished chunks do not cover the samples exactly (stale chunk files?)")
    with np.load(spans[0][2]) as z:
        layout = {k: (z[k].dtype, z[k].shape[1:]) for k in z.files}
    lacking = [k for k in require if k not in layout]
    if lacking:
        raise ChunkError(f"{spans[0][2].name} lacks {', '.join(lacking)} (written by an older version)")
    tmp = out_dir / (FOLDER + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        stepmax = _fill(tmp, spans, layout, n)
    except BaseException:  # a refused chunk, a full disk or Ctrl-C: no half-written folder stays
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    final = out_dir / FOLDER
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    return load_samples(out_dir), stepmax


def _fill(tmp, spans, layout, n):
    """Write every chunk's rows into ``tmp``/KEY.npy; the step maxima reduced over chunks,
    with the index of the sample attaining each under ``argmax_KEY`` where the chunks hold it."""
    outs = {k: np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=dt, shape=(n, *shape))
            for k, (dt, shape) in layout.items() if not k.startswith((STEPMAX, STEPARG))}
    stepmax = {}
    for s0, s1, f in spans:
        with np.load(f) as z:
            if set(z.files) != set(layout):
                raise ChunkError(f"{f.name} holds other arrays than {spans[0][2].name}")
            for k in z.files:
                v = z[k]
                if k.startswith(STEPARG):
                    continue  # with its maxima
                if k.startswith(STEPMAX):
                    m = v.max(axis=0)
                    key = k[len(STEPMAX):]
                    new = np.ones(m.shape, bool) if key not in stepmax else m > stepmax[key]
                    if STEPARG + key in z.files:
                        arg = np.take_along_axis(z[STEPARG + key], np.argmax(v, axis=0)[None], 0)[0]
                        stepmax[f"argmax_{key}"] = np.where(new, arg, stepmax.get(f"argmax_{key}", arg))
                    stepmax[key] = np.where(new, m, stepmax[key]) if key in stepmax else m
                elif v.shape != (s1 - s0, *layout[k][1]):
                    raise ChunkError(f"{f.name}: {k} has shape {v.shape}, not ({s1 - s0}, ...) as its span")
                else:
                    outs[k][s0:s1] = v
    for m in outs.values():
        m.flush()
    return stepmax
