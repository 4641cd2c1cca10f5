"""``Cartographer.like_naive_cartographer`` against the real ``naive-cartographer==3.0.1``.

The library needs Python 3.12, so it runs in ``.venv-ref`` (made by
``tools/ref_env.py --ensure``, which ``make test`` runs first) behind ``tools/ref_bridge.py``,
a subprocess speaking msgpack on a pipe.  Nothing of the library is copied here: it is
called, and its ``predict()`` is compared with ours to 1e-9 after every step of random
traces, the first step included, in the library's call order (observe, predict, act).

The slow oracle (``tests/model_oracle.py``) is compared with the library too, so that a
disagreement can be pinned on the right side.

Exactly one documented difference is reconciled, visibly, in
:func:`library_outcomes_with_issue_zero_rule`.
"""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path

import msgpack
import numpy as np
import pytest
from model_oracle import NAIVE_THRESHOLD, Oracle, irregular_calls, random_trace

from fnc_service.model import Cartographer

ROOT = Path(__file__).resolve().parent.parent
BRIDGE = ROOT / "tools" / "ref_bridge.py"
TOL = 1e-9


def _load_ref_env():
    spec = importlib.util.spec_from_file_location("ref_env", ROOT / "tools" / "ref_env.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ref_env = _load_ref_env()


class RefBridge:
    """A running ``tools/ref_bridge.py`` inside .venv-ref; always closed by its fixture."""

    def __init__(self, python: Path) -> None:
        self.proc = subprocess.Popen(
            [str(python), str(BRIDGE)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        self.unpacker = msgpack.Unpacker(raw=False)

    def call(self, **cmd):
        self.proc.stdin.write(msgpack.packb(cmd, use_bin_type=True))
        self.proc.stdin.flush()
        while True:
            for reply in self.unpacker:
                if not reply.get("ok"):
                    raise AssertionError(
                        f"reference library failed on {cmd.get('op')}: "
                        f"{reply.get('error')}\n{reply.get('trace', '')}"
                    )
                return reply
            chunk = self.proc.stdout.read1(1 << 20)
            if not chunk:
                err = self.proc.stderr.read().decode(errors="replace")
                raise AssertionError(f"ref_bridge exited (rc={self.proc.poll()}): {err[-2000:]}")
            self.unpacker.feed(chunk)

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.call(op="quit")
                self.proc.wait(timeout=10)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            for pipe in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
                pipe.close()


@pytest.fixture(scope="module")
def bridge():
    python = ref_env.ref_python()
    if python is None:
        base, tried = ref_env.find_python312()
        why = (
            "no Python 3.12 on this machine (tried: "
            + (", ".join(tried) or "python3.12 on PATH, $(pyenv root)/versions/3.12.*")
            + ")"
            if base is None
            else f"Python 3.12 found at {base} but .venv-ref is not set up"
        )
        pytest.skip(
            f"naive-cartographer==3.0.1 reference unavailable: {why}; "
            f"run `python tools/ref_env.py --ensure` (make test does)"
        )
    b = RefBridge(python)
    try:
        yield b
    finally:
        b.close()


def library_outcomes_with_issue_zero_rule(outcomes: np.ndarray, sensors) -> np.ndarray:
    """The library's outcome matrix with the issue's "0 where none passes" rule applied.

    Issue 2 ("Compatibility with naive-cartographer 3.0.1"): "predicted outcomes taken over
    features with s_i > 0.1 only (0 where none passes)".  The library starts its running max
    at -1e10, so when *no* feature passes the threshold every entry it returns is -1e10.
    Only in that case, and only after checking that every entry is exactly -1e10, this maps
    them to 0; every other value is compared untouched.
    """
    if any(float(v) > NAIVE_THRESHOLD for v in sensors):
        return outcomes
    assert np.all(outcomes == -1e10), "library outcomes with no active feature should be -1e10"
    return np.zeros_like(outcomes)


def _library_rewards_arg(rewards, k):
    # The library takes a bare number (or None) when it has one channel, a list otherwise.
    return rewards[0] if k == 1 else list(rewards)


def _assert_close(name, got, want, step):
    got = np.asarray(got, dtype=np.float64)
    want = np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape, f"step {step}: {name} shape {got.shape} != {want.shape}"
    err = float(np.max(np.abs(got - want))) if got.size else 0.0
    assert err <= TOL, (
        f"step {step}: {name} differs from naive-cartographer by {err:.3e}\n"
        f"ours={got!r}\nlibrary={want!r}"
    )


CONFIGS = [
    # (M, N, K, library keyword arguments), seeds below
    (6, 3, 1, {}),
    (5, 2, 3, {}),
    (7, 4, 2, {"feature_decay_rate": 0.4, "trace_decay_rate": 0.5, "reward_update_rate": 0.1}),
    (4, 1, 1, {"feature_decay_rate": 0.0, "trace_decay_rate": 1.0, "reward_update_rate": 0.3}),
    (8, 3, 2, {"feature_decay_rate": 0.75, "trace_decay_rate": 0.05}),
]


def _drive(bridge, model_factory, m, n, k, kwargs, seed, steps=60):
    """Run one random trace through the library and ``model_factory``'s model, comparing."""
    rng = np.random.default_rng(seed)
    trace = random_trace(rng, m, n, k, steps)
    bridge.call(op="new", n_sensors=m, n_actions=n, n_rewards=k, **kwargs)
    ours = model_factory(m, n, k, kwargs)
    # The features a default predict() uses: eq (4) with gamma_f = 1 - feature_decay_rate.
    # Only needed to tell the zero-rule helper which features were active.
    keep = 1.0 - kwargs.get("feature_decay_rate", 1.0)
    features = np.zeros(m)
    for t, step in enumerate(trace):
        bridge.call(
            op="observe", sensors=step["sensors"], rewards=_library_rewards_arg(step["rewards"], k)
        )
        ours.observe(step["sensors"], step["rewards"])
        features = np.maximum(np.asarray(step["sensors"]), keep * features)
        queries = [None] if step["whatif"] is None else [None, step["whatif"]]
        # One-hot what-ifs expose each feature's own sums, which predict()'s max over
        # features can hide behind a stronger feature.
        queries += [[1.0 if i == h else 0.0 for i in range(m)] for h in range(m)]
        for sensors in queries:
            ref = (
                bridge.call(op="predict")
                if sensors is None
                else bridge.call(op="predict", sensors=sensors)
            )
            mine = ours.predict() if sensors is None else ours.predict(sensors)
            outcomes, rewards, uncertainties = _as_triple(mine)
            basis = features if sensors is None else sensors
            ref_outcomes = library_outcomes_with_issue_zero_rule(np.asarray(ref["outcomes"]), basis)
            what = f"{'what-if ' if sensors is not None else ''}predict"
            _assert_close(f"{what} outcomes", outcomes, ref_outcomes, t)
            _assert_close(f"{what} rewards", rewards, ref["rewards"], t)
            _assert_close(f"{what} uncertainties", uncertainties, ref["uncertainties"], t)
        bridge.call(op="act", actions=step["actions"])
        ours.act(step["actions"])


def _as_triple(pred):
    if isinstance(pred, tuple):
        return pred
    return pred.outcomes, pred.rewards, pred.uncertainties


def _cartographer(m, n, k, kwargs):
    return Cartographer.like_naive_cartographer(m, n, n_rewards=k, **kwargs)


def _cartographer_sparse(m, n, k, kwargs):
    # The same preset with the sparse transition store the model uses for big M.
    params = {**_cartographer(m, n, k, kwargs).params, "storage": "sparse"}
    return Cartographer(m, n, k, **params)


def _oracle(m, n, k, kwargs):
    return Oracle.like_naive_cartographer(m, n, n_rewards=k, **kwargs)


@pytest.mark.parametrize("m,n,k,kwargs", CONFIGS)
@pytest.mark.parametrize("seed", [11, 12])
def test_like_naive_cartographer_matches_the_library_after_every_step(
    bridge, m, n, k, kwargs, seed
):
    _drive(bridge, _cartographer, m, n, k, kwargs, seed)


@pytest.mark.parametrize("m,n,k,kwargs", [(40, 5, 2, {}), (30, 3, 1, {"feature_decay_rate": 0.3})])
def test_sparse_storage_matches_the_library(bridge, m, n, k, kwargs):
    _drive(bridge, _cartographer_sparse, m, n, k, kwargs, seed=21, steps=80)


@pytest.mark.parametrize("factory", [_cartographer, _cartographer_sparse], ids=["dense", "sparse"])
def test_irregular_call_order_matches_the_library(bridge, factory):
    # Repeated observes and acts, and an act before the first observe: the library simply
    # applies its updates in whatever order they come, and so must we.
    m, n, k, kwargs = 5, 3, 2, {"feature_decay_rate": 0.5}
    rng = np.random.default_rng(31)
    bridge.call(op="new", n_sensors=m, n_actions=n, n_rewards=k, **kwargs)
    ours = factory(m, n, k, kwargs)
    for c, call in enumerate(irregular_calls(rng, random_trace(rng, m, n, k, 60))):
        if call[0] == "observe":
            bridge.call(op="observe", sensors=call[1], rewards=_library_rewards_arg(call[2], k))
            ours.observe(call[1], call[2])
        else:
            bridge.call(op="act", actions=call[1])
            ours.act(call[1])
        ref = bridge.call(op="predict")
        mine = ours.predict()
        basis = ours.feature_trace  # only decides whether the -1e10 rule applies
        _assert_close(
            "outcomes",
            mine.outcomes,
            library_outcomes_with_issue_zero_rule(np.asarray(ref["outcomes"]), basis),
            c,
        )
        _assert_close("rewards", mine.rewards, ref["rewards"], c)
        _assert_close("uncertainties", mine.uncertainties, ref["uncertainties"], c)


@pytest.mark.parametrize("m,n,k,kwargs", CONFIGS[:3])
def test_slow_oracle_compat_semantics_match_the_library(bridge, m, n, k, kwargs):
    # Keeps the oracle honest: the compat flags in tests/model_oracle.py describe the library.
    _drive(bridge, _oracle, m, n, k, kwargs, seed=99)


def test_zero_rule_helper_only_rewrites_the_all_inactive_case():
    inactive = np.full((3, 2), -1e10)
    assert np.array_equal(
        library_outcomes_with_issue_zero_rule(inactive, [0.1, 0.0]), np.zeros((3, 2))
    )
    active = np.array([[0.5, 0.0], [0.0, 0.25]])
    assert library_outcomes_with_issue_zero_rule(active, [0.2, 0.0]) is active
    with pytest.raises(AssertionError):
        library_outcomes_with_issue_zero_rule(np.zeros((1, 2)), [0.0, 0.0])


# -- the tooling behind these comparisons ---------------------------------------------------


def test_ref_env_ensure_is_idempotent_once_set_up(bridge):
    # ``bridge`` is only here to skip (with its reason) where .venv-ref cannot exist.
    import sys

    res = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "ref_env.py"), "--ensure"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0
    assert "nothing to do" in res.stdout, res.stdout


def test_ref_bridge_reports_failures_as_data_and_keeps_serving(bridge):
    bridge.call(op="new", n_sensors=2, n_actions=1)
    with pytest.raises(AssertionError, match="unknown op"):
        bridge.call(op="bogus")
    assert len(bridge.call(op="predict")["rewards"]) == 3


def test_benchmark_script_runs_and_prints_its_table():
    # A smoke run only (tiny, pure numpy, no reference): the figures come from the script.
    import sys

    res = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "bench_model.py"),
            "--case",
            "small",
            "--steps",
            "50",
            "--numba",
            "off",
            "--no-ref",
            "--no-tracemalloc",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "steps/s" in res.stdout and "small   ours-np" in res.stdout, res.stdout


def test_the_boosted_rate_is_uncapped_like_the_library(bridge):
    """SPEC 15 step 1.2: rate alpha + 1/(1 + occ) is not capped; with alpha > 0.5 the
    estimate passes the reward, in the library as in the preset."""
    bridge.call(op="new", n_sensors=1, n_actions=1, n_rewards=1, reward_update_rate=0.9)
    ours = Cartographer.like_naive_cartographer(1, 1, reward_update_rate=0.9)
    for sensors, reward, actions in (([1.0], None, [1]), ([1.0], 1.0, None)):
        bridge.call(op="observe", sensors=sensors, rewards=reward)
        ours.observe(sensors, [reward])
        if actions is not None:
            bridge.call(op="act", actions=actions)
            ours.act(actions)
    lib = bridge.call(op="predict", sensors=[1.0])["rewards"]
    got = ours.predict([1.0]).rewards.tolist()
    assert got == lib
    assert got[0] > 1.0
