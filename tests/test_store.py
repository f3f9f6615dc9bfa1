"""The per-sample store: chunks merged in index order into memory-mapped .npy files."""
import numpy as np
import pytest

from studies import _store


def write_chunk(d, s0, s1, rng):
    idx = np.arange(s0, s1)
    np.savez(d / f"chunk_{s0:08d}_{s1:08d}.npz", index=idx, max_e=np.stack([idx * 1.0] * 3, 1),
             finite=idx % 2 == 0, stepmax_step_eta=rng.random((1, 5, 3)),
             stepargmax_step_eta=rng.integers(s0, s1, (1, 5, 3)))


def test_chunks_merge_in_index_order_into_mapped_files(tmp_path):
    rng = np.random.default_rng(0)
    chunks = tmp_path / "chunks"
    chunks.mkdir()
    for s0, s1 in ((5, 7), (0, 3), (3, 5)):  # written out of order, uneven sizes
        write_chunk(chunks, s0, s1, rng)
    files = sorted(chunks.glob("chunk_*.npz"), reverse=True)
    expect_step = np.max([np.load(f)["stepmax_step_eta"][0] for f in files], axis=0)
    a, step = _store.merge_chunks(files, tmp_path, 7)
    assert set(a) == {"index", "max_e", "finite"} and all(isinstance(v, np.memmap) for v in a.values())
    np.testing.assert_array_equal(a["index"], np.arange(7))
    np.testing.assert_array_equal(a["max_e"][:, 1], np.arange(7.0))
    np.testing.assert_array_equal(a["finite"], np.arange(7) % 2 == 0)
    np.testing.assert_array_equal(step["step_eta"], expect_step)
    # the sample attaining each maximum: that of the chunk whose maximum it is
    which = np.argmax([np.load(f)["stepmax_step_eta"][0] for f in files], axis=0)
    args = np.stack([np.load(f)["stepargmax_step_eta"][0] for f in files])
    np.testing.assert_array_equal(step["argmax_step_eta"], np.take_along_axis(args, which[None], 0)[0])
    assert "stepargmax_step_eta" not in a
    assert not (tmp_path / "samples.partial").exists()
    b = _store.load_samples(tmp_path, mmap=False)
    assert not isinstance(b["max_e"], np.memmap) and b["max_e"].dtype == np.float64


@pytest.mark.parametrize("spans,n", [(((0, 3), (4, 7)), 7), (((0, 3), (2, 7)), 7), (((0, 3), (3, 7)), 8)])
def test_a_gap_an_overlap_or_a_short_run_is_refused(tmp_path, spans, n):
    rng = np.random.default_rng(1)
    for s0, s1 in spans:
        write_chunk(tmp_path, s0, s1, rng)
    with pytest.raises(_store.ChunkError, match="cover"):
        _store.merge_chunks(sorted(tmp_path.glob("chunk_*.npz")), tmp_path, n)
    assert not (tmp_path / "samples").exists()


def test_an_older_folder_with_samples_npz_still_loads(tmp_path):
    assert not _store.has_samples(tmp_path)
    np.savez(tmp_path / "samples.npz", max_e=np.ones((2, 3)))
    assert _store.has_samples(tmp_path)
    assert _store.load_samples(tmp_path)["max_e"].shape == (2, 3)


def test_a_refused_chunk_leaves_no_folder(tmp_path):
    """A chunk whose rows do not match its span, or a required array missing, is refused
    with nothing written."""
    rng = np.random.default_rng(2)
    write_chunk(tmp_path, 0, 3, rng)
    np.savez(tmp_path / "chunk_00000003_00000005.npz", index=np.arange(3, 5), max_e=np.zeros((3, 3)),
             finite=np.ones(2, bool), stepmax_step_eta=rng.random((1, 5, 3)),
             stepargmax_step_eta=np.full((1, 5, 3), 3))  # 3 rows for 2 samples
    files = sorted(tmp_path.glob("chunk_*.npz"))
    with pytest.raises(_store.ChunkError, match="shape"):
        _store.merge_chunks(files, tmp_path, 5)
    with pytest.raises(_store.ChunkError, match="older version"):
        _store.merge_chunks(files, tmp_path, 5, require=["stepmax_step_edot"])
    assert not (tmp_path / "samples").exists() and not (tmp_path / "samples.partial").exists()
