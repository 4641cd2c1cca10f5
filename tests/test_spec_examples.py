"""The worked example of protocol/SPEC.md section 14.2, read from the SPEC itself and
replayed on the model (every intermediate quantity, exactly) and on a real daemon (every
prediction reply, exactly)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from support.daemon import REPO_ROOT
from support.wire import admin, query, step_publisher, wait_until

from fnc_service.model import Cartographer
from protocol import codec, keys
from protocol.messages import reward_to_wire

SPEC = (REPO_ROOT / "protocol" / "SPEC.md").read_text(encoding="utf-8")


def _example() -> dict:
    m = re.search(r"<!-- worked-example -->\s*```json\n(.*?)\n```", SPEC, re.S)
    assert m, "SPEC.md has no worked-example block"
    return json.loads(m.group(1))


def _state(m: Cartographer) -> dict:
    M, n2 = m.n_features, m.n_actions + 2
    return {
        "f": m._f.tolist(),
        "X": m._x.reshape(M, n2).tolist(),
        "occ": m._occ.reshape(M, n2).tolist(),
        "Q": m._q.reshape(-1, M, n2)[0].tolist(),
        "T": m._t._a.reshape(M, n2, M).tolist(),
    }


def _reply(p, seq) -> dict:
    return {
        "seq": seq,
        "rewards": p.rewards.tolist(),
        "uncertainties": p.uncertainties.tolist(),
        "outcomes": p.outcomes.tolist(),
    }


def test_the_worked_example_is_what_the_model_computes():
    ex = _example()
    c = ex["create"]
    m = Cartographer(c["n_features"], c["n_actions"], c.get("n_rewards", 1), **c["params"])
    traces, seq, names = {}, None, c.get("reward_names") or ["0"]
    for entry in ex["script"]:
        if "step" in entry:
            s = entry["step"]
            if "sensors" in s:
                m.observe(s["sensors"], s.get("rewards"))
                seq = s["seq"]
            if "actions" in s:
                m.act(s["actions"])
                traces[s["seq"]] = m.trace()
            assert _state(m) == entry["state"], s
        elif "predict" in entry:
            p = m.predict(entry["predict"].get("sensors"))
            assert _reply(p, seq) == entry["reply"], entry["predict"]
        else:
            r = entry["reward"]
            k = names.index(r["channel"]) if isinstance(r["channel"], str) else r["channel"]
            if "at_seq" in r:
                m.feedback_trace(k, r["value"], *traces[r["at_seq"]])
            else:
                m.feedback(k, r["value"])
            assert _state(m)["Q"] == entry["Q"], r


def test_the_worked_example_is_what_a_daemon_answers(daemon, zsession):
    ex = _example()
    admin(zsession, "test", "create", **ex["create"])
    name = ex["create"]["name"]
    pub = step_publisher(zsession, name)
    rewards = zsession.declare_publisher(keys.reward(name))
    want = {"steps": 0, "actions": 0, "feedback": 0}

    def reached() -> bool:
        got = query(zsession, keys.info(name))["counters"]
        return all(got[k] == v for k, v in want.items())

    for entry in ex["script"]:
        if "step" in entry:
            s = entry["step"]
            pub.put(codec.encode(s))
            want["steps"] += "sensors" in s
            want["actions"] += "actions" in s
            wait_until(reached, what=f"{s} applied")
        elif "predict" in entry:
            got = query(zsession, keys.predict(name), entry["predict"])
            assert got == entry["reply"]
            for key in ("rewards", "uncertainties"):
                np.testing.assert_array_equal(got[key], entry["reply"][key])
        else:
            r = entry["reward"]
            rewards.put(
                codec.encode(reward_to_wire(r["channel"], r["value"], at_seq=r.get("at_seq")))
            )
            want["feedback"] += 1
            wait_until(reached, what=f"{r} applied")


def test_the_presets_boosted_rate_is_not_capped():
    """SPEC 15 step 1.2 / 16.2: rate alpha + 1/(1 + occ), uncapped; X = occ = 1 after one
    completion, so a reward r moves Q by (alpha + 1/2) * r, past r when alpha > 0.5."""
    alpha = 0.9
    m = Cartographer.like_naive_cartographer(1, 1, reward_update_rate=alpha)
    m.observe([1.0])
    m.act([1])
    m.observe([1.0], [1.0])
    rate = alpha + 1.0 / (1.0 + 1.0)
    got = m.predict([1.0]).rewards
    assert got[0] == (1.0 - 0.0) * 1.0 * rate  # action column: X = occ = 1
    assert got[0] > 1.0  # overshoots the reward: not capped at 1
    low = Cartographer.like_naive_cartographer(1, 1, reward_update_rate=0.5)
    for step in ([1.0], [1.0], [1.0]):
        low.observe(step, [1.0])
        low.act([1])
        assert low.predict([1.0]).rewards[0] <= 1.0  # alpha <= 0.5: never past r


class SpecModel:
    """SPEC section 15 written out literally in plain Python floats: the loops, the
    order of operations and the comparisons exactly as the SPEC states them. A second
    implementation that follows the text must agree with the service to the bit."""

    def __init__(self, M: int, N: int, K: int, p: dict) -> None:
        self.M, self.N, self.K, self.n2 = M, N, K, N + 2
        self.p = p
        self.f = [0.0] * M
        self.X = [[0.0] * self.n2 for _ in range(M)]
        self.occ = [[0.0] * self.n2 for _ in range(M)]
        self.Q = [[[0.0] * self.n2 for _ in range(M)] for _ in range(K)]
        self.T = [[[0.0] * M for _ in range(self.n2)] for _ in range(M)]
        self.acts = 0

    def _rate(self, i: int, j: int) -> float:
        a = self.p["learning_rate"]
        return a + 1 / (1 + self.occ[i][j]) if self.p["reward_boost"] else a

    def _reward(self, k: int, r: float, X) -> None:
        for i in range(self.M):
            for j in range(self.n2):
                q = self.Q[k][i][j]
                self.Q[k][i][j] = q + ((r - q) * X[i][j]) * self._rate(i, j)

    def observe(self, s, rewards) -> None:
        tt, floor = self.p["transition_threshold"], self.p["trace_floor"]
        if self.acts > 0:
            for i in range(self.M):
                for j in range(self.n2):
                    x = self.X[i][j]
                    if x > tt and x != 0:
                        for k in range(self.M):
                            if s[k] > tt and s[k] != 0:
                                self.T[i][j][k] = self.T[i][j][k] + x * s[k]
            for k, r in enumerate(rewards):
                if r is not None:
                    self._reward(k, r, self.X)
        for i in range(self.M):
            d = self.f[i] * self.p["feature_memory"]
            if d < floor:
                d = 0.0
            self.f[i] = max(s[i], d)

    def act(self, a):
        A = [float(v) for v in a] + [1.0 if not any(a) else 0.0, 1.0]
        floor = self.p["trace_floor"]
        for i in range(self.M):
            for j in range(self.n2):
                v = self.X[i][j] * self.p["trace_memory"]
                if v < floor:
                    v = 0.0
                self.X[i][j] = max(v, self.f[i] * A[j])
                self.occ[i][j] = self.occ[i][j] + self.X[i][j]
        self.acts += 1
        return [row[:] for row in self.X]

    def end_episode(self) -> None:
        """Section 15, step 6."""
        self.f = [0.0] * self.M
        self.X = [[0.0] * self.n2 for _ in range(self.M)]

    def predict(self, s=None):
        s = self.f if s is None else s
        feats = [i for i in range(self.M) if s[i] != 0]
        othr = self.p["outcome_threshold"]
        outcomes = [[0.0] * self.M for _ in range(self.n2)]
        unc = [0.0] * self.n2
        rewards = [0.0] * self.n2
        for j in range(self.n2):
            for k in range(self.M):
                for i in feats:
                    if s[i] > othr:
                        v = s[i] * (self.T[i][j][k] * (1 / (self.occ[i][j] + 1)))
                        outcomes[j][k] = max(outcomes[j][k], v)
            if not (self.acts == 0 and self.p["uncertainty_before_first_act"] == "zero"):
                for i in feats:
                    unc[j] = max(unc[j], s[i] * (1 / (1 + self.occ[i][j])))
            if not feats:
                continue
            total = None
            for k in range(self.K):
                acc = tot = None
                for i in feats:
                    v = s[i] * self.Q[k][i][j]
                    if acc is None:
                        acc, tot = v, s[i]
                    elif self.p["reward_aggregation"] == "max":
                        acc = v if v > acc else acc
                    else:
                        acc, tot = acc + v, tot + s[i]
                if self.p["reward_aggregation"] == "max":
                    value = 0.0 if len(feats) < self.M and not acc >= 0 else acc
                else:
                    value = acc / tot
                total = value if total is None else total + value
            rewards[j] = total
        return {"rewards": rewards, "uncertainties": unc, "outcomes": outcomes}


@pytest.mark.parametrize(
    "create",
    [
        {},
        {"params": {"trace_floor": 0.0, "feature_memory": 0.6}},
        {
            "params": {
                "reward_boost": True,
                "transition_threshold": 0.2,
                "outcome_threshold": 0.3,
                "feature_memory": 0.4,
                "trace_memory": 0.8,
                "learning_rate": 0.2,
            }
        },
        {
            "params": {
                "reward_aggregation": "max",
                "uncertainty_before_first_act": "zero",
                "storage": "sparse",
                "trace_floor": 0.05,
                "feature_memory": 0.5,
            }
        },
        {"preset": "naive-cartographer"},
        {
            "preset": "naive-cartographer",
            "params": {"feature_decay_rate": 0.3, "reward_update_rate": 0.7, "storage": "sparse"},
        },
    ],
    ids=["paper", "exact", "boost-thresholds", "max-zero-sparse", "preset", "preset-tuned"],
)
def test_section_15_as_written_agrees_with_the_service_to_the_bit(create):
    from fnc_service.daemon.config import InstanceSpec
    from fnc_service.daemon.instance import build_model

    M, N, K = 4, 2, 2
    spec = InstanceSpec.model_validate(
        {"name": "x", "n_features": M, "n_actions": N, "n_rewards": K, **create}
    )
    model = build_model(spec)
    ref = SpecModel(M, N, K, model.params)
    rng = np.random.default_rng(15)
    traces: dict[int, tuple] = {}
    pending = False
    for seq in range(80):
        s = [float(v) if rng.random() < 0.6 else 0.0 for v in rng.random(M).round(2)]
        r = [round(float(rng.normal()), 3) if rng.random() < 0.6 else None for _ in range(K)]
        if pending:  # a newer observation auto-completes the pending step
            model.act(np.zeros(N))
            traces[seq - 1] = model.trace(), ref.act([0] * N)
        model.observe(s, r)
        ref.observe(s, r)
        pending = rng.random() < 0.2
        if not pending:
            a = [int(v) for v in rng.random(N) < 0.4]
            model.act(a)
            traces[seq] = model.trace(), ref.act(a)
        if rng.random() < 0.12:  # the episode ends here (section 3.3)
            model.end_episode()
            ref.end_episode()
            pending = False
        if rng.random() < 0.3 and traces:
            k, v = int(rng.integers(K)), round(float(rng.normal()), 3)
            if rng.random() < 0.5:
                at = int(rng.choice(sorted(traces)[-10:]))
                model.feedback_trace(k, v, *traces[at][0])
                ref._reward(k, v, traces[at][1])
            else:
                model.feedback(k, v)
                ref._reward(k, v, ref.X)
        what_if = None if rng.random() < 0.5 else [float(x) for x in rng.random(M).round(2)]
        p = model.predict(what_if)
        want = ref.predict(what_if)
        assert p.rewards.tolist() == want["rewards"], seq
        assert p.uncertainties.tolist() == want["uncertainties"], seq
        assert p.outcomes.tolist() == want["outcomes"], seq
