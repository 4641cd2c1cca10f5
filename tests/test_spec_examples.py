"""The worked example of protocol/SPEC.md section 14.2, read from the SPEC itself and
replayed on the model (every intermediate quantity, exactly) and on a real daemon (every
prediction reply, exactly)."""

from __future__ import annotations

import json
import re

import numpy as np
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
    return {"f": m._f.tolist(), "X": m._x.reshape(M, n2).tolist(),
            "occ": m._occ.reshape(M, n2).tolist(), "Q": m._q.reshape(-1, M, n2)[0].tolist(),
            "T": m._td.reshape(M, n2, M).tolist()}


def _reply(p, seq) -> dict:
    return {"seq": seq, "rewards": p.rewards.tolist(), "uncertainties": p.uncertainties.tolist(),
            "outcomes": p.outcomes.tolist()}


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
            rewards.put(codec.encode(reward_to_wire(r["channel"], r["value"],
                                                    at_seq=r.get("at_seq"))))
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
