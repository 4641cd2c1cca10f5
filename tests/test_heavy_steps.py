"""Heavy steps: the transition store works in slices (other threads get the GIL between
them), with the same bits as one call, and ``growth_bytes`` / ``growth_bound`` really
bound how much a step grows the model (the service's memory budget relies on it)."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

from fnc_service.model import Cartographer, kernels
from fnc_service.model import transitions as tr
from fnc_service.model.transitions import SparseTransitions

PATHS = [False] + ([True] if kernels.kernel_path() != "numpy" else [])


def _run(store: SparseTransitions, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n_rows, n_cols = store.n_rows, store.n_cols
    for _ in range(40):
        rows = np.sort(rng.choice(n_rows, rng.integers(1, n_rows), replace=False))
        cols = np.sort(rng.choice(n_cols, rng.integers(1, n_cols), replace=False))
        store.add_outer(rows, rng.random(rows.size) + 0.01, cols, rng.random(cols.size) + 0.01)
        x = np.where(rng.random(n_rows) < 0.3, rng.random(n_rows), 0.0)
        store.add_outer_where(x, rng.random(n_cols), 0.2)


@pytest.mark.parametrize("use_numba", PATHS)
@pytest.mark.parametrize("seed", [1, 2])
def test_sliced_adds_give_the_same_bits_as_one_call(monkeypatch, use_numba, seed):
    whole = SparseTransitions(60, 90, use_numba=use_numba, merge_min=4, dense_fill=0.3)
    _run(whole, seed)
    monkeypatch.setattr(tr, "CHUNK_WORK", 7)  # a slice of one row or a few
    monkeypatch.setattr(tr, "GROW_STEP_BYTES", 64)  # the arena grows in many steps
    sliced = SparseTransitions(60, 90, use_numba=use_numba, merge_min=4, dense_fill=0.3)
    _run(sliced, seed)
    for a, b in zip(whole.to_coo(), sliced.to_coo(), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert whole.nnz == sliced.nnz


@pytest.mark.parametrize("use_numba", PATHS)
def test_growth_bytes_bounds_what_an_add_grows(use_numba):
    rng = np.random.default_rng(5)
    t = SparseTransitions(200, 300, use_numba=use_numba, merge_min=8, dense_fill=0.25)
    for _ in range(60):
        rows = np.sort(rng.choice(200, rng.integers(1, 120), replace=False))
        cols = np.sort(rng.choice(300, rng.integers(1, 200), replace=False))
        bound = t.growth_bytes(rows, cols.size)
        before = t.nbytes
        t.add_outer(rows, rng.random(rows.size) + 0.01, cols, rng.random(cols.size) + 0.01)
        assert t.nbytes - before <= bound


@pytest.mark.parametrize("m_features, density", [(300, 0.4), (20_000, 0.003)])
def test_model_growth_bound_holds_with_an_auto_completed_step(m_features, density):
    # 300: traces as whole arrays; 20,000 x (2 + 2) rows: the active-rows path
    m = Cartographer(n_features=m_features, n_actions=2, n_rewards=1, storage="sparse")
    assert m._t.grows and m._whole == (m_features == 300)
    rng = np.random.default_rng(3)
    pending = False
    for i in range(30):
        s = np.where(rng.random(m_features) < density, rng.random(m_features), 0.0)
        bound = m.growth_bound(s, act_first=pending)
        before, xa_before = m.nbytes, m._xa.nbytes
        if pending:
            m.act_valid(np.zeros(2))
        m.observe_valid(s, np.zeros(1), np.ones(1, bool))
        # what is not bounded: the active-pair index, at most 8 bytes a pair
        assert m.nbytes - before - (m._xa.nbytes - xa_before) <= bound, i
        assert m._xa.nbytes <= 8 * m.n_features * (m.n_actions + 2)
        pending = i % 3 == 0  # every third step is left for the next one to complete
        if not pending:
            m.act_valid((rng.random(2) < 0.5).astype(float))


def test_a_heavy_step_lets_other_threads_run():
    """An M=3000, N=1 all-ones step on a model that holds every entry already is ~18M
    entry updates in compiled kernels that hold the GIL; sliced, another Python thread
    keeps running during it (as one call it did not run at all)."""
    m = Cartographer(n_features=3000, n_actions=1, n_rewards=1)
    ones = np.ones(3000)
    for _ in range(3):
        m.observe_valid(ones.copy(), np.zeros(1), np.ones(1, bool))
        m.act_valid(np.ones(1))
    ticks: list[float] = []
    stop = threading.Event()

    def other() -> None:
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.0005)

    old = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    th = threading.Thread(target=other)
    th.start()
    try:
        time.sleep(0.01)
        t0 = time.perf_counter()
        m.observe_valid(ones.copy(), np.zeros(1), np.ones(1, bool))
        t1 = time.perf_counter()
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(old)
    during = [t for t in ticks if t0 < t < t1]
    gaps = np.diff([t0, *during, t1])
    # Loose: the step takes tens to hundreds of ms; the other thread must not wait
    # for all of it (a single kernel call gave no tick at all during the step).
    assert len(during) >= 3, f"{len(during)} ticks during a {t1 - t0:.3f} s step"
    assert gaps.max() < max(0.1, 0.5 * (t1 - t0)), gaps.max()


def test_snapshot_container_bytes_are_unchanged_by_packing_views():
    """arrayfile.pack joins array views and computes the CRC part by part (no full copies
    holding the GIL); the bytes are those of the straightforward layout."""
    import struct
    import zlib

    import msgpack

    from fnc_service.model import arrayfile

    arrays = {
        "a": np.arange(7, dtype=np.int64),
        "b": np.zeros((0, 5)),
        "c": np.ones(3) * 2.5,
        "d": np.arange(12, dtype=np.uint16).reshape(3, 4),
        "e": np.zeros(0),
    }
    blob = arrayfile.pack(b"FNCTEST0", 3, {"k": 1}, arrays)
    header = {
        "k": 1,
        "arrays": [[n, a.dtype.str, list(a.shape), int(a.nbytes)] for n, a in arrays.items()],
    }
    hb = msgpack.packb(header, use_bin_type=True)
    body = (
        struct.pack("<8sHI", b"FNCTEST0", 3, len(hb))
        + hb
        + b"".join(a.tobytes() for a in arrays.values())
    )
    assert blob == body + struct.pack("<I", zlib.crc32(body))
    _, got_header, got = arrayfile.unpack(blob, b"FNCTEST0", 3)
    assert got_header["k"] == 1
    for name, a in arrays.items():
        assert got[name].shape == a.shape and np.array_equal(got[name], a)
