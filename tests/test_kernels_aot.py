"""The AOT-compiled kernels (``tools/build_kernels.py``) against the JIT and numpy paths.

When ``fnc_service/model/kernels/_aot_kernels.*.so`` is built from the current kernel sources
it is the kernel source used by default, a process using it never imports numba, and models and
transition stores hold the same bits (models also predict the same bits) as with the
numba JIT kernels or numpy. Each path is selected in-process by resetting the loaders'
cached choice (``fnc_service.model.kernels``).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest
from dense_transitions import DenseTransitions
from model_oracle import random_trace

import fnc_service.model.cartographer as model_module
from fnc_service.model import Cartographer, kernels
from fnc_service.model import transitions as tr


def _built_module():
    """The AOT module if built from the current sources, whatever the environment says."""
    try:
        mod = importlib.import_module("fnc_service.model.kernels._aot_kernels")
    except ImportError:
        return None
    return mod if mod.source_hash() == kernels.source_hash() else None


AOT = _built_module()
HAS_NUMBA = importlib.util.find_spec("numba") is not None
pytestmark = pytest.mark.skipif(
    AOT is None, reason="AOT kernels not built (or stale): run tools/build_kernels.py"
)
CLEAN_ENV = {k: v for k, v in os.environ.items() if k not in ("FNC_NO_NUMBA", "FNC_NO_AOT")}


def _use(monkeypatch, path: str) -> None:
    """Make stores and models created from now on use ``path``'s kernels."""
    monkeypatch.setattr(kernels, "_model", None)
    monkeypatch.setattr(kernels, "_tables", {})
    if path == "aot":
        monkeypatch.setattr(kernels, "_source", ("aot", AOT))
    elif path == "jit":
        if not HAS_NUMBA:
            pytest.skip("numba is not installed: no JIT path to compare with")
        from fnc_service.model.kernels import transition_kernels as _kernels

        monkeypatch.setattr(kernels, "_source", ("jit", _kernels))
    else:
        monkeypatch.setattr(kernels, "_source", ("numpy", None))
    assert kernels.kernel_path() == path


def _models(monkeypatch, paths, **kw) -> dict[str, Cartographer]:
    out = {}
    for path in paths:
        _use(monkeypatch, path)
        out[path] = Cartographer(**kw)
    return out


def _run(models: dict, trace, *, exact_predictions) -> None:
    for step in trace:
        preds = {}
        for name, m in models.items():
            m.observe(step["sensors"], step["rewards"])
            preds[name] = [m.predict(), m.predict(step["whatif"])]
            m.act(step["actions"])
        ref = preds[exact_predictions[0]]
        for name in exact_predictions[1:]:
            for p, q in zip(ref, preds[name], strict=True):
                for f in ("outcomes", "rewards", "uncertainties"):
                    assert getattr(p, f).tobytes() == getattr(q, f).tobytes(), (name, f)


def _check_same_bytes(models: dict) -> None:
    blobs = {name: m.to_bytes() for name, m in models.items()}
    first = next(iter(blobs.values()))
    assert all(b == first for b in blobs.values()), {k: len(b) for k, b in blobs.items()}


def test_aot_is_the_default_and_needs_no_numba():
    code = (
        "import sys, numpy as np\n"
        "from fnc_service.model import Cartographer, kernels, transitions as tr\n"
        "m = Cartographer(n_features=30, n_actions=2, n_rewards=1, storage='sparse')\n"
        "assert isinstance(m._t, tr.SparseTransitions)\n"
        "for _ in range(3):\n"
        "    m.observe(np.linspace(0, 1, 30), [1.0]); m.predict(); m.act([1, 0])\n"
        "assert m._t.nnz > 0\n"
        "k = m._t._kn.add_outer_kernel\n"
        "print(kernels.kernel_path(), kernels.HAVE_NUMBA, type(kernels.model_table()).__name__,\n"
        "      k.__name__,\n"
        "      'numba' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, env=CLEAN_ENV
    ).stdout.split()
    assert out == ["aot", "False", "module", "add_outer_kernel__u2", "False"]


def test_the_fast_lane_runs_on_the_aot_module_without_numba():
    # the daemon's batch scanner and multi-step kernel are AOT kernels like the others: a
    # daemon taking plain batches never imports numba (~60 MB more resident)
    code = (
        "import sys\n"
        "from protocol import codec\n"
        "from protocol.messages import step_to_wire\n"
        "from fnc_service.daemon.config import InstanceSpec\n"
        "from fnc_service.daemon.instance import Instance\n"
        "spec = InstanceSpec(name='a', n_features=4, n_actions=2, n_rewards=1)\n"
        "inst = Instance.create(spec)\n"
        "msgs = [codec.encode(step_to_wire(i, [0.5] * 4, [1.0], [1, 0])) for i in range(70)]\n"
        "print(inst.apply_plain_batch(codec.batch_payload(msgs), 1024),\n"
        "      inst.model.steps, 'numba' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, env=CLEAN_ENV
    ).stdout.split()
    assert out == ["70", "70", "False"]


def test_no_numba_environment_still_selects_numpy():
    code = (
        "import sys\n"
        "from fnc_service.model import Cartographer, kernels, transitions as tr\n"
        "m = Cartographer(n_features=8, n_actions=2, n_rewards=1)\n"
        "t = tr.SparseTransitions(10, 10)\n"
        "print(kernels.kernel_path(), kernels.model_table(), m._k, t._kn, t._numba,\n"
        "      kernels.AOT_MODULE in sys.modules, 'numba' in sys.modules)\n"
    )
    env = dict(CLEAN_ENV, FNC_NO_NUMBA="1")
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env
    ).stdout.split()
    assert out == ["numpy", "None", "None", "None", "False", "False", "False"]


def test_no_aot_environment_selects_jit():
    if not HAS_NUMBA:
        pytest.skip("numba is not installed")
    code = (
        "import sys\nfrom fnc_service.model import kernels, transitions as tr\n"
        "tr.SparseTransitions(10, 10)\nprint(kernels.kernel_path(), 'numba' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=True,
        capture_output=True,
        text=True,
        env=dict(CLEAN_ENV, FNC_NO_AOT="1"),
    ).stdout.split()
    assert out == ["jit", "True"]


def test_stale_module_is_ignored(monkeypatch):
    monkeypatch.delenv("FNC_NO_NUMBA", raising=False)
    monkeypatch.delenv("FNC_NO_AOT", raising=False)
    monkeypatch.setattr(kernels, "_disabled", False)
    assert kernels._load_aot() is AOT
    monkeypatch.setattr(kernels, "source_hash", lambda: AOT.source_hash() ^ 1)
    assert kernels._load_aot() is None


def test_each_store_gets_the_variant_of_its_column_dtype(monkeypatch):
    _use(monkeypatch, "aot")
    small = tr.SparseTransitions(4, 1 << 16)
    big = tr.SparseTransitions(4, (1 << 16) + 1)
    assert small._cols.dtype == np.uint16 and big._cols.dtype == np.int32
    assert small._kn.add_outer_kernel is AOT.add_outer_kernel__u2
    assert big._kn.max_into_kernel is AOT.max_into_kernel__i4


@pytest.mark.parametrize("seed", [11, 12])
@pytest.mark.parametrize(
    "kw",
    [
        dict(n_features=9, n_actions=3, n_rewards=2, trace_floor=0.05),
        dict(
            n_features=6,
            n_actions=2,
            n_rewards=3,
            trace_floor=0.0,
            reward_boost=True,
            transition_threshold=0.1,
            outcome_threshold=0.1,
            reward_aggregation="max",
            uncertainty_before_first_act="zero",
        ),
        dict(n_features=12, n_actions=2, n_rewards=2, storage="sparse", trace_floor=0.0),
    ],
    ids=["dense", "dense-boost-max", "sparse-whole"],
)
def test_models_are_bit_identical_on_every_path(monkeypatch, kw, seed):
    models = _models(monkeypatch, ["aot", "jit", "numpy"], **kw)
    assert models["aot"]._k is AOT and models["numpy"]._k is None
    rng = np.random.default_rng(seed)
    trace = random_trace(rng, kw["n_features"], kw["n_actions"], kw["n_rewards"], 60)
    _run(models, trace, exact_predictions=["aot", "jit", "numpy"])
    for m in models.values():
        m.feedback(0, 0.5)
    _check_same_bytes(models)


@pytest.mark.parametrize("seed", [21, 22])
def test_active_row_path_is_bit_identical(monkeypatch, seed):
    monkeypatch.setattr(model_module, "WHOLE_TRACE_ROWS", 0)
    kw = dict(n_features=14, n_actions=3, n_rewards=2, storage="sparse", trace_floor=0.05)
    models = _models(monkeypatch, ["aot", "jit", "numpy"], **kw)
    assert not models["aot"]._whole and models["aot"]._k is None
    assert models["aot"]._t._kn.add_outer_kernel is AOT.add_outer_kernel__u2
    rng = np.random.default_rng(seed)
    trace = random_trace(rng, kw["n_features"], kw["n_actions"], kw["n_rewards"], 60)
    _run(models, trace, exact_predictions=["aot", "jit", "numpy"])
    _check_same_bytes(models)


def test_int32_columns_model_is_bit_identical(monkeypatch):
    # M > 65536: the arena's columns are int32, so the "__i4" exports run
    monkeypatch.setattr(model_module, "WHOLE_TRACE_ROWS", 0)
    M = (1 << 16) + 100
    kw = dict(n_features=M, n_actions=1, n_rewards=1, trace_floor=0.05)
    models = _models(monkeypatch, ["aot", "jit", "numpy"], **kw)
    assert models["aot"]._t._cols.dtype == np.int32
    rng = np.random.default_rng(31)
    for _ in range(12):
        s = np.zeros(M)
        on = rng.choice(M, 40, replace=False)
        s[on] = rng.random(40)
        r = [float(rng.random())]
        a = [int(rng.integers(2))]
        preds = []
        for m in models.values():
            m.observe(s, r)
            preds.append(m.predict().outcomes.tobytes())
            m.act(a)
        assert preds[0] == preds[1] == preds[2]
    _check_same_bytes(models)


@pytest.mark.parametrize("n_cols", [300, (1 << 16) + 7])
def test_transition_stores_are_identical_on_every_path(monkeypatch, n_cols):
    stores = {}
    for path in ("aot", "jit", "numpy"):
        _use(monkeypatch, path)
        stores[path] = tr.SparseTransitions(60, n_cols, merge_min=1)
    stores["dense"] = DenseTransitions(60, n_cols)
    assert stores["numpy"]._kn is None and stores["jit"]._kn is not stores["aot"]._kn
    rng = np.random.default_rng(7)
    for step in range(150):  # long rows: tails merged, rows moved, arena compacted
        rows = np.sort(rng.choice(60, 10, replace=False))
        cols = np.sort(rng.choice(n_cols, int(rng.integers(1, 40)), replace=False))
        xs, sv = rng.random(10) + 0.05, rng.random(cols.size) + 0.05
        for t in stores.values():
            t.add_outer(rows, xs, cols, sv)
        if step % 25 == 0:
            feats = np.sort(rng.choice(20, 5, replace=False))
            occ = rng.random((20, 3))
            outs = []
            for t in stores.values():
                out = np.zeros((3, n_cols))
                t.max_into(out, feats, np.full(5, 0.5), occ)
                outs.append(out.tobytes())
            assert len(set(outs)) == 1
    coo = {name: [a.tobytes() for a in t.to_coo()] for name, t in stores.items()}
    assert all(c == coo["aot"] for c in coo.values())
    r, c, _ = stores["aot"].to_coo()
    for i in range(0, r.size, max(1, r.size // 50)):
        got = {t.get(int(r[i]), int(c[i])) for t in stores.values()}
        assert len(got) == 1 and got.pop() > 0.0
