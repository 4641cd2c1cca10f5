"""Transition stores: sparse (numba and numpy paths) and dense agree bit for bit."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from dense_transitions import DenseTransitions, make_transitions

from fnc_service.model import kernels
from fnc_service.model.transitions import SparseTransitions
from protocol.errors import SnapshotError

# compiled kernels (AOT module or numba JIT, whichever this process uses) and numpy
PATHS = [False] + ([True] if kernels.kernel_path() != "numpy" else [])


def _stores(n_rows, n_cols, merge_min=4, dense=True):
    """Every store and path; "dense" (the numpy path) is the one the others are held to."""
    stores = {}
    for use_numba in PATHS:
        path = "numba" if use_numba else "numpy"
        if dense and path == "numpy":
            stores["dense"] = DenseTransitions(n_rows, n_cols)
        stores["sparse-" + path] = SparseTransitions(
            n_rows, n_cols, use_numba=use_numba, merge_min=merge_min
        )
        if use_numba:
            # rows turn dense early: sparse and dense rows side by side in one store
            stores["sparse-numba-rows"] = SparseTransitions(
                n_rows, n_cols, use_numba=True, merge_min=merge_min, dense_fill=0.2
            )
    return stores


class DictReference:
    """The plainest possible store: a dict of (row, col) -> float, loop by loop."""

    def __init__(self):
        self.d = {}

    def add_outer(self, rows, xs, cols, svals):
        for r, x in zip(rows.tolist(), xs.tolist(), strict=True):
            for c, s in zip(cols.tolist(), svals.tolist(), strict=True):
                inc = x * s
                if (r, c) in self.d:
                    self.d[(r, c)] += inc
                elif inc != 0.0:
                    self.d[(r, c)] = 0.0 + inc

    def max_into(self, out, feats, weights, occ):
        n_a2 = out.shape[0]
        for i, w in zip(feats.tolist(), weights.tolist(), strict=True):
            for (r, k), v in self.d.items():
                if r // n_a2 == i:
                    j = r % n_a2
                    out[j, k] = max(out[j, k], w * (v * (1.0 / (occ[i, j] + 1.0))))

    def to_coo(self):
        keys = sorted(self.d)
        rows = np.array([k[0] for k in keys], dtype=np.int64)
        cols = np.array([k[1] for k in keys], dtype=np.int64)
        return rows, cols, np.array([self.d[k] for k in keys], dtype=np.float64)


def _random_op(rng, n_feat, n_a2, n_cols, hot):
    """Rows/cols drawn mostly from a small hot set, so entries are hit again and again."""
    n_rows = n_feat * n_a2
    pool_r = hot if rng.random() < 0.8 else np.arange(n_rows)
    rows = np.sort(rng.choice(pool_r, rng.integers(0, min(25, len(pool_r)) + 1), replace=False))
    cols = np.sort(rng.choice(n_cols, rng.integers(0, min(9, n_cols) + 1), replace=False))
    # fuzzy values, some tiny (and products that underflow to 0.0 must create nothing)
    xs = rng.random(rows.shape[0]) ** 3 + 1e-9
    xs[rng.random(rows.shape[0]) < 0.1] = 5e-324  # times svals < 0.5 this rounds to 0.0
    svals = rng.random(cols.shape[0]) + 1e-12
    return rows, xs, cols, svals


def _assert_same_coo(a, b):
    for x, y, name in zip(a, b, ("rows", "cols", "vals"), strict=True):
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y), name
        if name == "vals":
            assert x.tobytes() == y.tobytes()


@pytest.mark.parametrize("seed", range(6))
def test_random_sequences_agree_bitwise_across_stores_and_reference(seed):
    rng = np.random.default_rng(seed)
    n_feat, n_a2 = int(rng.integers(3, 30)), int(rng.integers(1, 6))
    n_cols = int(rng.integers(1, 40))
    n_rows = n_feat * n_a2
    hot = rng.choice(n_rows, max(1, n_rows // 4), replace=False)
    stores = _stores(n_rows, n_cols, merge_min=int(rng.integers(1, 50)))
    if seed == 5:
        # more than 65536 columns: int32 instead of uint16 column indices
        n_cols = 70_000
        stores = _stores(n_rows, n_cols, merge_min=3, dense=n_rows <= 40)
        assert stores["sparse-numpy"]._cols.dtype == np.int32
    ref = DictReference()
    occ = rng.random((n_feat, n_a2)) * 5
    for step in range(150):
        op = _random_op(rng, n_feat, n_a2, n_cols, hot)
        ref.add_outer(*op)
        for t in stores.values():
            t.add_outer(*op)
        occ += rng.random((n_feat, n_a2))
        feats = np.sort(rng.choice(n_feat, rng.integers(0, n_feat + 1), replace=False))
        weights = rng.random(feats.shape[0]) + 1e-3
        start = rng.random((n_a2, n_cols)) * 0.01 * (rng.random() < 0.5)
        want = start.copy()
        ref.max_into(want, feats, weights, occ)
        for name, t in stores.items():
            got = start.copy()
            t.max_into(got, feats, weights, occ)
            assert got.tobytes() == want.tobytes(), (name, step)
        if step % 37 == 0:
            coo = ref.to_coo()
            for name, t in stores.items():
                assert t.nnz == coo[0].shape[0], name
                _assert_same_coo(t.to_coo(), coo)
        r, k = int(rng.integers(n_rows)), int(rng.integers(n_cols))
        for t in stores.values():
            assert t.get(r, k) == ref.d.get((r, k), 0.0)
        if ref.d and step % 5 == 0:
            (r, k), v = next(iter(ref.d.items()))
            for t in stores.values():
                assert t.get(r, k) == v
    coo = ref.to_coo()
    for t in stores.values():
        _assert_same_coo(t.to_coo(), coo)


@pytest.mark.parametrize("seed", range(3))
def test_restored_store_continues_bit_identically(seed):
    rng = np.random.default_rng(100 + seed)
    n_feat, n_a2, n_cols = 12, 3, 17
    n_rows = n_feat * n_a2
    hot = np.arange(0, n_rows, 2)
    stores = _stores(n_rows, n_cols, merge_min=8)
    assert len(stores) == 1 + len(PATHS) + (len(PATHS) - 1)  # dense, sparse per path, rows
    ops = [_random_op(rng, n_feat, n_a2, n_cols, hot) for _ in range(120)]
    for op in ops[:60]:
        for t in stores.values():
            t.add_outer(*op)
    restored = {}
    for name, t in stores.items():
        # restore every store from the dense store's snapshot: formats are shared
        if name.startswith("sparse") and seed % 2:
            restored[name] = type(t).from_csr(n_rows, n_cols, *stores["dense"].to_csr())
        else:
            restored[name] = type(t).from_coo(n_rows, n_cols, *stores["dense"].to_coo())
        _assert_same_coo(restored[name].to_coo(), t.to_coo())
        for a, b in zip(restored[name].to_csr(), t.to_csr(), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    occ = rng.random((n_feat, n_a2))
    for op in ops[60:]:
        for d in (stores, restored):
            for t in d.values():
                t.add_outer(*op)
    want = np.zeros((n_a2, n_cols))
    stores["dense"].max_into(want, np.arange(n_feat), np.ones(n_feat), occ)
    for d in (stores, restored):
        for name, t in d.items():
            got = np.zeros((n_a2, n_cols))
            t.max_into(got, np.arange(n_feat), np.ones(n_feat), occ)
            assert got.tobytes() == want.tobytes(), name
            _assert_same_coo(t.to_coo(), stores["dense"].to_coo())


def test_sparse_memory_grows_with_entries_not_with_table_size():
    t = SparseTransitions(120_000, 10_000)
    before = t.nbytes
    t.add_outer(np.arange(0, 1200, 4), np.ones(300), np.arange(0, 10_000, 500), np.ones(20))
    assert t.nnz == 6000
    # row pointers dominate when empty; a dense table would need 9.6 GB
    assert before < 8 * 1024**2
    assert t.nbytes - before < 6000 * 64
    assert t.get(4, 500) == 1.0 and t.get(5, 500) == 0.0


def test_make_transitions_picks_dense_for_small_and_sparse_for_large_tables():
    assert isinstance(make_transitions(16 * 6, 16), DenseTransitions)
    assert isinstance(make_transitions(1000 * 12, 1000), SparseTransitions)
    assert isinstance(make_transitions(96, 16, storage="sparse"), SparseTransitions)
    assert isinstance(make_transitions(12_000, 1000, storage="dense"), DenseTransitions)
    with pytest.raises(ValueError, match="storage"):
        make_transitions(4, 4, storage="compressed")
    with pytest.raises(ValueError, match="n_cols"):
        make_transitions(4, 0)


def _good_coo():
    return (np.array([0, 0, 2, 5]), np.array([1, 3, 0, 3]), np.array([0.5, 1.0, 2.0, 3.0]))


BAD_COO = {
    "row out of range": lambda r, c, v: (np.array([0, 0, 2, 6]), c, v),
    "negative col": lambda r, c, v: (r, np.array([1, 3, -1, 3]), v),
    "col out of range": lambda r, c, v: (r, np.array([1, 4, 0, 3]), v),
    "unsorted rows": lambda r, c, v: (np.array([0, 2, 0, 5]), c, v),
    "unsorted cols": lambda r, c, v: (r, np.array([3, 1, 0, 3]), v),
    "duplicate entry": lambda r, c, v: (r, np.array([1, 1, 0, 3]), v),
    "nan value": lambda r, c, v: (r, c, np.array([0.5, np.nan, 2.0, 3.0])),
    "inf value": lambda r, c, v: (r, c, np.array([0.5, np.inf, 2.0, 3.0])),
    "zero value": lambda r, c, v: (r, c, np.array([0.5, 0.0, 2.0, 3.0])),
    "negative value": lambda r, c, v: (r, c, np.array([0.5, -1.0, 2.0, 3.0])),
    "length mismatch": lambda r, c, v: (r, c[:3], v),
    "float rows": lambda r, c, v: (r.astype(float), c, v),
    "string vals": lambda r, c, v: (r, c, np.array(["a", "b", "c", "d"])),
    "2-d rows": lambda r, c, v: (r.reshape(2, 2), c.reshape(2, 2), v.reshape(2, 2)),
}


@pytest.mark.parametrize("kind", sorted(BAD_COO))
@pytest.mark.parametrize("cls", [DenseTransitions, SparseTransitions])
def test_from_coo_rejects_bad_data_with_a_snapshot_error(cls, kind):
    r, c, v = BAD_COO[kind](*_good_coo())
    with pytest.raises(SnapshotError, match="transitions"):
        cls.from_coo(6, 4, r, c, v)
    # the good data is accepted, so the rejection above is about the defect alone
    cls.from_coo(6, 4, *_good_coo())


def _good_csr():
    return SparseTransitions.from_coo(6, 4, *_good_coo()).to_csr()


BAD_CSR = {
    "short indptr": lambda p, c, v: (p[:-1], c, v),
    "indptr not from 0": lambda p, c, v: (p + 1, c, v),
    "decreasing indptr": lambda p, c, v: (np.array([0, 2, 1, 3, 3, 3, 4]), c, v),
    "too few cols": lambda p, c, v: (p, c[:3], v),
    "col out of range": lambda p, c, v: (p, np.array([1, 4, 0, 3]), v),
    "unsorted cols in a row": lambda p, c, v: (p, np.array([3, 1, 0, 3]), v),
    "duplicate col in a row": lambda p, c, v: (p, np.array([1, 1, 0, 3]), v),
    "nan value": lambda p, c, v: (p, c, np.array([0.5, np.nan, 2.0, 3.0])),
    "zero value": lambda p, c, v: (p, c, np.array([0.5, 0.0, 2.0, 3.0])),
    "float cols": lambda p, c, v: (p, c.astype(float), v),
}


@pytest.mark.parametrize("kind", sorted(BAD_CSR))
@pytest.mark.parametrize("cls", [DenseTransitions, SparseTransitions])
def test_from_csr_rejects_bad_data_with_a_snapshot_error(cls, kind):
    p, c, v = BAD_CSR[kind](*_good_csr())
    with pytest.raises(SnapshotError, match="transitions"):
        cls.from_csr(6, 4, p, c, v)
    t = cls.from_csr(6, 4, *_good_csr())
    _assert_same_coo(t.to_coo(), tuple(np.asarray(a, dtype=a.dtype) for a in _good_coo()))


@pytest.mark.parametrize("shape", [(0, 4), (6, -1), (True, 4), (6.0, 4)])
def test_from_coo_rejects_bad_shapes(shape):
    with pytest.raises(SnapshotError, match="n_"):
        SparseTransitions.from_coo(*shape, *_good_coo())


def test_out_of_range_indices_are_refused_before_reaching_a_kernel():
    for t in _stores(12, 5).values():
        with pytest.raises(ValueError, match="rows"):
            t.add_outer(np.array([3, 12]), np.ones(2), np.array([1]), np.ones(1))
        with pytest.raises(ValueError, match="cols"):
            t.add_outer(np.array([3]), np.ones(1), np.array([-1, 2]), np.ones(2))
        with pytest.raises(ValueError, match="feats"):
            t.max_into(np.zeros((3, 5)), np.array([4]), np.ones(1), np.zeros((4, 3)))
        assert t.nnz == 0


def test_numba_is_imported_only_by_a_store_that_uses_it():
    code = (
        "import sys\n"
        "from fnc_service.model import kernels, transitions as tr\n"
        "tr.SparseTransitions(10, 10, use_numba=False)\n"
        "assert 'numba' not in sys.modules\n"
        "tr.SparseTransitions(10, 10)\n"
        "assert ('numba' in sys.modules) == kernels.HAVE_NUMBA\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_numpy_path_is_used_when_numba_is_disabled_by_environment():
    code = (
        "import numpy as np, sys\n"
        "from fnc_service.model import kernels, transitions as tr\n"
        "assert not kernels.HAVE_NUMBA and 'numba' not in sys.modules\n"
        "t = tr.SparseTransitions(400, 100)\n"
        "rng = np.random.default_rng(5)\n"
        "for _ in range(50):\n"
        "    t.add_outer(np.sort(rng.choice(400, 30, replace=False)), rng.random(30) + .1,\n"
        "                np.sort(rng.choice(100, 5, replace=False)), rng.random(5) + .1)\n"
        "r, c, v = t.to_coo()\n"
        "sys.stdout.write(repr((len(v), float(v.sum()))))\n"
    )
    env = dict(os.environ, FNC_NO_NUMBA="1")
    got = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout
    rng = np.random.default_rng(5)
    t = DenseTransitions(400, 100)
    for _ in range(50):
        t.add_outer(
            np.sort(rng.choice(400, 30, replace=False)),
            rng.random(30) + 0.1,
            np.sort(rng.choice(100, 5, replace=False)),
            rng.random(5) + 0.1,
        )
    v = t.to_coo()[2]
    assert got == repr((len(v), float(v.sum())))


def test_an_increment_that_underflows_to_zero_creates_no_entry():
    for name, t in _stores(4, 3).items():
        t.add_outer(np.array([1]), np.array([5e-324]), np.array([0, 2]), np.array([0.25, 1.0]))
        assert t.nnz == 1, name
        assert t.get(1, 0) == 0.0 and t.get(1, 2) == 5e-324
        _assert_same_coo(t.to_coo(), (np.array([1]), np.array([2]), np.array([5e-324])))


def test_long_rows_that_grow_by_a_few_entries_a_step_stay_exact():
    # long rows fed a few new columns per call: unsorted tails, tail merges, relocations
    rng = np.random.default_rng(7)
    n_feat, n_a2, n_cols = 3, 2, 300
    stores = _stores(n_feat * n_a2, n_cols, merge_min=16)
    ref = DictReference()
    for step in range(400):
        rows = np.sort(rng.choice(n_feat * n_a2, int(rng.integers(1, 4)), replace=False))
        cols = np.sort(rng.choice(n_cols, int(rng.integers(1, 12)), replace=False))
        xs, svals = rng.random(rows.shape[0]) + 0.1, rng.random(cols.shape[0]) + 0.1
        ref.add_outer(rows, xs, cols, svals)
        for t in stores.values():
            t.add_outer(rows, xs, cols, svals)
        if step % 50 == 49:
            occ = rng.random((n_feat, n_a2))
            want = np.zeros((n_a2, n_cols))
            ref.max_into(want, np.arange(n_feat), np.ones(n_feat), occ)
            for name, t in stores.items():
                for (r, k), v in ref.d.items():
                    assert t.get(r, k) == v, name
                got = np.zeros((n_a2, n_cols))
                t.max_into(got, np.arange(n_feat), np.ones(n_feat), occ)
                assert got.tobytes() == want.tobytes(), name
    for t in stores.values():
        _assert_same_coo(t.to_coo(), ref.to_coo())


@pytest.mark.skipif(len(PATHS) == 1, reason="the compiled kernels are not available here")
def test_rows_past_the_fill_turn_dense_and_keep_every_value():
    rng = np.random.default_rng(3)
    n_rows, n_cols = 40, 120
    ref = DictReference()
    t = SparseTransitions(n_rows, n_cols, use_numba=True, merge_min=1, dense_fill=0.25)
    numpy_store = SparseTransitions(n_rows, n_cols, use_numba=False, merge_min=1)
    for _ in range(200):
        rows = np.sort(rng.choice(n_rows, 6, replace=False))
        cols = np.sort(rng.choice(n_cols, 7, replace=False))
        xs, sv = rng.random(6) + 0.01, rng.random(7) + 0.01
        for store in (ref, t, numpy_store):
            store.add_outer(rows, xs, cols, sv)
        # a row turns dense when touched holding 30 (= 0.25 * 120) entries, never before
        assert np.all(t._length[t._slot >= 0] >= 30)
        assert np.all(t._slot[t._length < 30] == -1)
    dense_rows = np.flatnonzero(t._slot >= 0)
    assert dense_rows.size > 10 and np.all(t._length[dense_rows] >= 30)
    assert t._st[3] == dense_rows.size and np.all(t._cap[dense_rows] == 0)
    _assert_same_coo(t.to_coo(), ref.to_coo())
    _assert_same_coo(numpy_store.to_coo(), ref.to_coo())
    for (r, k), v in ref.d.items():
        assert t.get(r, k) == v
    occ = rng.random((n_rows // 4, 4))
    for feats in (np.arange(10), np.array([1, 7])):
        want, got = np.zeros((4, n_cols)), np.zeros((4, n_cols))
        ref.max_into(want, feats, np.ones(feats.size), occ)
        t.max_into(got, feats, np.ones(feats.size), occ)
        assert got.tobytes() == want.tobytes()
    # a snapshot of a store with dense rows restores as plain sparse rows, same entries
    back = SparseTransitions.from_csr(n_rows, n_cols, *t.to_csr())
    _assert_same_coo(back.to_coo(), ref.to_coo())


@pytest.mark.parametrize("path", PATHS)
def test_where_forms_equal_the_explicit_selection(path):
    rng = np.random.default_rng(11)
    n_feat, n_a2, n_cols = 30, 4, 50
    a = SparseTransitions(n_feat * n_a2, n_cols, use_numba=path, merge_min=1)
    b = SparseTransitions(n_feat * n_a2, n_cols, use_numba=path, merge_min=1)
    for step in range(120):
        x = rng.random(n_feat * n_a2) * (rng.random(n_feat * n_a2) < 0.3)
        s = rng.random(n_cols) * (rng.random(n_cols) < 0.4)
        thr = (0.0, 0.1, 0.5)[step % 3]
        a.add_outer_where(x, s, thr)
        rows, cols = np.flatnonzero(x > thr), np.flatnonzero(s > thr)
        b.add_outer(rows, x[rows], cols, s[cols])
        if step % 10 == 0:
            _assert_same_coo(a.to_coo(), b.to_coo())
            w = rng.random(n_feat) * (rng.random(n_feat) < 0.5)
            occ = rng.random((n_feat, n_a2)) * 3
            got, want = np.zeros((n_a2, n_cols)), np.zeros((n_a2, n_cols))
            a.max_into_where(got, w, thr, occ)
            feats = np.flatnonzero(w > thr)
            b.max_into(want, feats, w[feats], occ)
            assert got.tobytes() == want.tobytes()
    _assert_same_coo(a.to_coo(), b.to_coo())
    with pytest.raises(ValueError, match="thr"):
        a.add_outer_where(np.zeros(n_feat * n_a2), np.zeros(n_cols), -0.1)
    with pytest.raises(ValueError, match="x must be"):
        a.add_outer_where(np.zeros(3), np.zeros(n_cols), 0.0)
    with pytest.raises(ValueError, match="s must be"):
        a.max_into_where(np.zeros((n_a2, n_cols)), np.zeros(3), 0.0, np.zeros((3, n_a2)))


@pytest.mark.skipif(len(PATHS) == 1, reason="the compiled kernels are not available here")
def test_blocks_rows_leave_are_reused_so_growth_needs_fewer_compactions():
    # rows growing a few entries a call relocate again and again; the numpy path (no free
    # lists) is the baseline
    rng = np.random.default_rng(5)
    n_rows, n_cols = 600, 400
    stores = {
        p: SparseTransitions(n_rows, n_cols, use_numba=p, merge_min=1, dense_fill=1.0)
        for p in PATHS
    }
    counts = dict.fromkeys(PATHS, 0)
    for p, t in stores.items():
        orig = t._compact

        def counted(orig=orig, p=p):
            counts[p] += 1
            orig()

        t._compact = counted
    freed = reused = False
    fast = stores[True]
    for _ in range(300):
        rows = np.sort(rng.choice(n_rows, 60, replace=False))
        cols = np.sort(rng.choice(n_cols, 6, replace=False))
        xs, sv = rng.random(60) + 0.1, rng.random(6) + 0.1
        before_free, before_used = int(fast._st[4]), int(fast._st[0])
        for t in stores.values():
            t.add_outer(rows, xs, cols, sv)
        freed |= fast._st[4] > 0
        # a relocation served from a free list: free slots fell, the arena end stayed
        reused |= bool(fast._st[4] < before_free and fast._st[0] == before_used)
    assert freed and reused
    _assert_same_coo(stores[True].to_coo(), stores[False].to_coo())
    assert counts[True] < counts[False], counts


@pytest.mark.skipif(len(PATHS) == 1, reason="the compiled kernels are not available here")
def test_full_rows_skip_only_updates_that_round_to_nothing():
    # Rows made full (every column stored) get increments from far below to just above
    # the skip bound (entry / 2**54, with the largest s of the call): the kernel store
    # skips some rows whole and must still hold exactly what the plain loop holds.
    from fnc_service.model.kernels.transition_kernels import LB_REFRESH

    rng = np.random.default_rng(5)
    n_rows, n_cols = 8, 16
    ref = DictReference()
    t = SparseTransitions(n_rows, n_cols, use_numba=True, merge_min=1, dense_fill=0.25)
    numpy_store = SparseTransitions(n_rows, n_cols, use_numba=False, merge_min=1)
    stores = (ref, t, numpy_store)
    every = np.arange(n_cols)
    for _ in range(3):  # rows 0..5 full
        xs, svals = rng.random(6) + 0.5, rng.random(n_cols) + 0.5
        for store in stores:
            store.add_outer(np.arange(6), xs, every, svals)
    assert np.all(t._length[:6] == n_cols)
    least = min(v for (r, _), v in ref.d.items() if r < 6)
    skipped = []
    for step in range(4 * LB_REFRESH):
        rows = np.sort(rng.choice(n_rows, 5, replace=False))
        cols = np.sort(rng.choice(n_cols, int(rng.integers(1, 6)), replace=False))
        svals = rng.random(cols.size) * (3.0 if step % 3 == 0 else 1.0) + 1e-3
        smax = float(svals.max())
        # x * smax around least / 2**54: some rows skipped, some just not, half-ulp ties
        scale = rng.choice([1e-30, 0.25, 0.999, 1.0, 1.001, 2.0, 4.0, 1e6], rows.size)
        xs = least * 2.0**-54 / smax * scale
        xs[rng.random(rows.size) < 0.2] = rng.random() + 0.1  # a big one: entries grow
        before = t.rows_skipped
        for store in stores:
            store.add_outer(rows, xs, cols, svals)
        skipped.append(t.rows_skipped - before)
    assert sum(skipped) > 0 and t.rows_skipped == sum(skipped)
    assert numpy_store.rows_skipped == 0  # the numpy path does every add
    _assert_same_coo(t.to_coo(), ref.to_coo())
    _assert_same_coo(numpy_store.to_coo(), ref.to_coo())
    # the bound is a true lower bound of each full row, and only full rows have one
    for r in range(n_rows):
        if t._lb[r, 0] > 0:
            assert t._length[r] == n_cols
            assert all(t._lb[r, 0] <= v for (rr, _), v in ref.d.items() if rr == r)


@pytest.mark.skipif(not kernels.transition_table(), reason="the dense-row pool is kernel-only")
def test_a_reserved_pool_gives_the_bits_and_sizes_of_a_resized_one():
    """A pool of at least RESERVE_MIN_BYTES capacity lives in one reserved mapping that
    grows in place (huge pages where the kernel gives them); a store made to grow its
    pool with resize holds the same entries and both read back the same rows; growth
    stays within growth_bytes (the service's memory budget relies on it)."""
    import fnc_service.model.transitions as tr

    n_rows, n_cols = 700, 800  # 4.5 MB of pool capacity
    assert n_rows * n_cols * 8 >= tr.RESERVE_MIN_BYTES
    reserved = SparseTransitions(n_rows, n_cols, dense_fill=0.05)
    resized = SparseTransitions(n_rows, n_cols, dense_fill=0.05)
    resized._pool_tried = True  # as where no reservation can be had: it grows by resize
    rng = np.random.default_rng(11)
    for _ in range(40):
        rows = np.sort(rng.choice(n_rows, rng.integers(1, 300), replace=False))
        cols = np.sort(rng.choice(n_cols, rng.integers(1, 120), replace=False))
        xs, svals = rng.random(rows.size) + 0.01, rng.random(cols.size) + 0.01
        bound, before = reserved.growth_bytes(rows, cols.size), reserved.nbytes
        for t in (reserved, resized):
            t.add_outer(rows, xs, cols, svals)
        # the budget's bound holds; the reserved pool never holds more than n_rows rows
        # (resize rounds its growth up past them), so it is never the larger
        assert reserved.nbytes - before <= bound
        assert reserved.nbytes <= resized.nbytes and reserved._pool.shape[0] <= n_rows
    if sys.platform.startswith("linux"):
        assert reserved._pool_map is not None  # the reservation really was made
    assert resized._pool_map is None and int(reserved._st[3]) > 100  # many dense rows
    for a, b in zip(reserved.to_coo(), resized.to_coo(), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    out_a, out_b = np.zeros((7, n_cols)), np.zeros((7, n_cols))
    occ = rng.random((n_rows // 7, 7))
    s = rng.random(n_rows // 7)
    reserved.max_into_where(out_a, s, 0.3, occ)
    resized.max_into_where(out_b, s, 0.3, occ)
    assert np.array_equal(out_a, out_b)


@pytest.mark.skipif(len(PATHS) == 1, reason="the dense-row pool is kernel-only")
@pytest.mark.parametrize("step_rows", [1, 3, 1000])
def test_dense_rows_put_in_row_order_keep_every_bit(monkeypatch, step_rows):
    """_relayout moves the pool's dense rows into row order (in slices of step_rows rows,
    so a cycle of the permutation is cut between kernel calls): every entry, every
    prediction and the snapshot stay the same bits as those of a store never relaid,
    and the store keeps working (more rows turn dense, more sums are added) after it."""
    import fnc_service.model.transitions as tr

    monkeypatch.setattr(tr, "RELAYOUT_STEP_BYTES", step_rows * 8 * 90)
    n_rows, n_cols = 60, 90
    monkeypatch.setattr(tr, "RELAYOUT_PAYBACK", 10**9)  # only the relayouts asked for here
    plain = SparseTransitions(n_rows, n_cols, dense_fill=0.1)
    relaid = SparseTransitions(n_rows, n_cols, dense_fill=0.1)
    rng = np.random.default_rng(21)
    occ = rng.random((n_rows // 6, 6))
    relayouts = 0
    for step in range(120):
        rows = np.sort(rng.choice(n_rows, rng.integers(1, 20), replace=False))
        cols = np.sort(rng.choice(n_cols, rng.integers(1, 30), replace=False))
        xs, sv = rng.random(rows.size) + 0.01, rng.random(cols.size) + 0.01
        for t in (plain, relaid):
            t.add_outer(rows, xs, cols, sv)
        if step % 7 == 3:
            before = relaid._slot.copy()
            relaid._relayout()
            relayouts += int(not np.array_equal(before, relaid._slot))
            dense = np.flatnonzero(relaid._slot >= 0)
            # row order: the k-th dense row (by row index) is pool row k
            assert np.array_equal(relaid._slot[dense], np.arange(dense.size))
        for a, b in zip(plain.to_coo(), relaid.to_coo(), strict=True):
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
        out_a, out_b = np.zeros((6, n_cols)), np.zeros((6, n_cols))
        s = rng.random(n_rows // 6)
        plain.max_into_where(out_a, s, 0.2, occ)
        relaid.max_into_where(out_b, s, 0.2, occ)
        assert out_a.tobytes() == out_b.tobytes()
    # the relayouts really moved rows, and the plain store's pool really is out of order
    assert relayouts >= 3 and int(relaid._st[3]) == int(plain._st[3]) > 30
    dense = np.flatnonzero(plain._slot >= 0)
    assert not np.array_equal(plain._slot[dense], np.arange(dense.size))
    for r in range(n_rows):
        for k in range(0, n_cols, 7):
            assert plain.get(r, k) == relaid.get(r, k)


@pytest.mark.skipif(len(PATHS) == 1, reason="the dense-row pool is kernel-only")
def test_relayouts_come_when_due_and_not_before(monkeypatch):
    """_relayout_if_due: a relayout comes after the add call at which the rows out of
    order, summed over the add calls since the last one, reach RELAYOUT_PAYBACK times
    the dense rows, and at no other; after it the pool is in row order."""
    import fnc_service.model.transitions as tr

    payback = 3
    monkeypatch.setattr(tr, "RELAYOUT_PAYBACK", payback)
    t = SparseTransitions(40, 50, dense_fill=0.1)
    rng = np.random.default_rng(5)
    in_order = owed = 0  # the rule, kept here independently of the store
    came = 0
    for _ in range(80):
        rows = np.sort(rng.choice(40, 4, replace=False))
        cols = np.sort(rng.choice(50, 6, replace=False))
        t.add_outer(rows, rng.random(4) + 0.1, cols, rng.random(6) + 0.1)
        dense = int(t._st[3])
        owed += dense - in_order
        due = owed >= payback * dense and dense > in_order
        if due:
            in_order, owed = dense, 0
            came += 1
        assert t._in_order == in_order  # a relayout came exactly when due
        rows_d = np.flatnonzero(t._slot >= 0)
        if due:
            assert np.array_equal(t._slot[rows_d], np.arange(rows_d.size))
    assert came >= 3 and int(t._st[3]) > came
