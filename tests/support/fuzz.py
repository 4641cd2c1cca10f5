"""Hypothesis strategies of malformed protocol-v1 messages, and an event ledger.

Every strategy here draws a message that is invalid *by construction* (each one
carries at least one defect the protocol forbids), together with what the daemon
must answer::

    msg = data.draw(bad_step(M, N, K, max_payload=4096))      # -> Put(key=None, payload)
    q = data.draw(bad_predict(M, max_payload=4096))            # -> Query(..., codes={"invalid"})

``EventLog`` counts the daemon's events by ``(where, kind, topic, code)`` so that a test can
wait until every rejection it caused has been published, and spot any extra one.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import zenoh
from hypothesis import strategies as st

from protocol import codec, keys
from protocol.errors import FncError

__all__ = [
    "Put",
    "Query",
    "EventLog",
    "junk_bytes",
    "deep_bytes",
    "with_raw_field",
    "oversized",
    "bad_step",
    "bad_reward",
    "bad_predict",
    "bad_info",
    "bad_admin",
    "ghost_name",
    "bad_chunk",
    "WILDCARD_PUT_KEYS",
    "WILDCARD_QUERY_KEYS",
    "KNOWN_CODES",
    "MSGPACK_DEPTH",
]

#: Codes a reply_err may carry (SPEC section 9); "internal" means a daemon bug.
KNOWN_CODES = frozenset(
    {"invalid", "too_large", "not_found", "exists", "not_ready", "storage", "conflict"}
)
#: msgpack-python refuses nesting deeper than this (StackError).
MSGPACK_DEPTH = 1024
_MAX_SEQ = 2**63 - 1

#: Wildcard put keys and how many of the daemon's intake subscribers each one reaches
#: (``fnc/*/step`` and ``fnc/*/reward``): one ``bad_key`` event per subscriber reached.
WILDCARD_PUT_KEYS = {
    "fnc/*/step": 1,
    "fnc/**/step": 1,
    "fnc/*/reward": 1,
    "fnc/**/reward": 1,
    "*/*/step": 1,
    "**/reward": 1,
    "**/step": 1,
}
WILDCARD_QUERY_KEYS = (
    "fnc/*/predict",
    "fnc/**/predict",
    "fnc/*/info",
    "fnc/**/info",
    "fnc/**",
    "fnc/*/*",
    "**/predict",
    "*/*/info",
)


@dataclass(frozen=True)
class Put:
    """A put: ``key`` None means the instance key of the topic under test."""

    payload: bytes
    label: str
    too_large: bool = False


@dataclass(frozen=True)
class Query:
    payload: bytes
    label: str
    codes: frozenset = field(default_factory=lambda: frozenset({"invalid"}))


# ---------------------------------------------------------------------- building blocks
def _numeric(text: str) -> bool:
    for conv in (int, float):
        try:
            conv(text)
            return True
        except ValueError:
            pass
    return False


def _decodes_to_map(data: bytes) -> bool:
    try:
        codec.decode_map(data, empty_ok=True)
    except FncError:
        return False
    return True


#: Random bytes that are not a msgpack map (a map could be a valid request).
junk_bytes = st.binary(min_size=1, max_size=300).filter(lambda b: not _decodes_to_map(b))


def deep_bytes(depth: int, *, maps: bool = False) -> bytes:
    """``depth`` nested one-element arrays (or ``{"a": ...}`` maps) around a nil."""
    return (b"\x81\xa1a" if maps else b"\x91") * depth + b"\xc0"


def with_raw_field(obj: dict, name: str, raw: bytes) -> bytes:
    """``obj`` encoded with one more field whose value is the raw msgpack ``raw``."""
    rest = {k: v for k, v in obj.items() if k != name}  # the field must come last
    head = codec.encode({**rest, name: None})
    assert head.endswith(b"\xc0")
    return head[:-1] + raw


def oversized(max_payload: int) -> st.SearchStrategy[bytes]:
    """A well-formed map just over ``max_payload`` bytes (junk fields or a long list)."""

    def build(extra: int, kind: int) -> bytes:
        n = max_payload + extra
        if kind == 0:
            return codec.encode({"seq": 1, "sensors": [0.5] * (n // 9 + 1)})
        if kind == 1:
            return codec.encode({"pad": "x" * n})
        return b"\x00" * n

    return st.builds(build, st.integers(1, 3 * max_payload), st.integers(0, 2))


def huge_list(values: st.SearchStrategy, n: int, max_payload: int) -> st.SearchStrategy[list]:
    """A list of the wrong length, up to what fits under the payload limit."""
    top = max(n + 2, (max_payload - 200) // 10)
    return (
        st.integers(0, top)
        .filter(lambda k: k != n)
        .flatmap(lambda k: st.lists(values, min_size=k, max_size=k))
    )


#: Any integer msgpack can encode.
msg_int = st.integers(-(2**63), 2**64 - 1)
unit = st.one_of(st.floats(0.0, 1.0), st.sampled_from([0, 1, -0.0, 0.0, 1.0]))
#: Anything msgpack can carry that is not a number (bools are probed separately).
not_number = st.one_of(
    st.none(),
    st.text(max_size=8),
    st.binary(max_size=8),
    st.lists(st.integers(0, 1), max_size=3),
    st.dictionaries(st.text(max_size=3), msg_int, max_size=2),
)
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])
out_of_unit = st.one_of(
    non_finite,
    st.floats(1.0, 1e308, exclude_min=True),
    st.floats(-1e308, 0.0, exclude_max=True),
    st.integers(2, 2**64 - 1),
    st.integers(-(2**63), -1),
)
bad_unit = st.one_of(out_of_unit, not_number)
bad_binary = st.one_of(
    non_finite,
    st.floats(allow_nan=False).filter(lambda v: v not in (0.0, 1.0)),
    st.integers(2, 2**64 - 1),
    st.integers(-(2**63), -1),
    not_number,
)
bad_reward_entry = st.one_of(
    non_finite,
    st.text(max_size=8),
    st.binary(max_size=8),
    st.lists(st.floats(0, 1), max_size=3),
    st.dictionaries(st.text(max_size=3), msg_int, max_size=2),
)
#: Not an integer in [0, 2^63-1] (``True`` included: a bool is not a seq).
bad_seq = st.one_of(
    st.integers(-(2**63), -1),
    st.integers(_MAX_SEQ + 1, 2**64 - 1),
    st.floats(),
    st.booleans(),
    st.text(max_size=8),
    st.binary(max_size=8),
    st.lists(msg_int, max_size=2),
    st.none(),
)
not_a_list = st.one_of(
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=8),
    st.binary(max_size=8),
    st.booleans(),
    st.dictionaries(st.text(max_size=3), msg_int, max_size=2),
)
top_level_not_map = st.one_of(
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.text(max_size=20),
    st.binary(max_size=20),
    st.booleans(),
    st.lists(msg_int, max_size=5),
).map(codec.encode)
non_string_keys = st.dictionaries(st.integers(-5, 5), msg_int, min_size=1, max_size=3).map(
    lambda d: msgpack.packb(d)
)
unknown_field = st.text(min_size=1, max_size=10)
#: Nesting msgpack accepts inside a field (the enclosing map takes one level): often
#: close to the limit, where recursive code (repr, validation) runs out of stack.
inner_depth = st.one_of(
    st.integers(2, 64),
    st.integers(MSGPACK_DEPTH - 100, MSGPACK_DEPTH - 2),
    st.integers(MSGPACK_DEPTH - 40, MSGPACK_DEPTH - 2),
)
ghost_name = st.from_regex(r"\Afz[A-Za-z0-9_.-]{0,20}\Z")


def _bad_vector(
    good: st.SearchStrategy, bad: st.SearchStrategy, n: int, max_payload: int
) -> st.SearchStrategy:
    """A vector meant to hold ``n`` values, broken in one of several ways."""

    def one_bad(vals: list, i: int, v: object) -> list:
        vals = list(vals)
        vals[i % len(vals)] = v
        return vals

    return st.one_of(
        huge_list(good, n, max_payload),
        st.builds(one_bad, st.lists(good, min_size=n, max_size=n), st.integers(0, n - 1), bad),
        st.lists(st.lists(good, min_size=1, max_size=2), min_size=n, max_size=n),  # nested
        not_a_list,
    )


def _frame(inner: st.SearchStrategy[bytes], max_payload: int) -> st.SearchStrategy[Put]:
    """A put payload: the field-level defect ``inner`` or a top-level one."""
    field_level = inner.map(lambda b: Put(b, "field"))
    return st.one_of(
        field_level,
        field_level,
        field_level,  # the richest kind: drawn most often
        junk_bytes.map(lambda b: Put(b, "junk bytes")),
        top_level_not_map.map(lambda b: Put(b, "not a map")),
        non_string_keys.map(lambda b: Put(b, "non-string keys")),
        st.just(codec.encode(None)).map(lambda b: Put(b, "nil")),
        st.integers(MSGPACK_DEPTH + 1, max_payload - 1).map(
            lambda d: Put(deep_bytes(d), "nested beyond msgpack's limit")
        ),
        st.integers(MSGPACK_DEPTH + 1, (max_payload - 1) // 3).map(
            lambda d: Put(deep_bytes(d, maps=True), "nested maps beyond msgpack's limit")
        ),
        oversized(max_payload).map(lambda b: Put(b, "oversized", too_large=True)),
    )


# ---------------------------------------------------------------------- steps
def bad_step(m: int, n: int, k: int, *, max_payload: int, last_seq: int) -> st.SearchStrategy[Put]:
    """A step put that must be rejected by an instance (M, N, K) whose last step is
    ``last_seq`` and completed (so an act-only message at ``seq > last_seq`` is invalid)."""
    seqs = st.integers(0, _MAX_SEQ)
    base = st.fixed_dictionaries(
        {"seq": seqs, "sensors": st.lists(unit, min_size=m, max_size=m)},
        optional={
            "rewards": st.lists(st.one_of(st.none(), st.floats(-1e9, 1e9)), min_size=k, max_size=k),
            "actions": st.lists(st.sampled_from([0, 1, 0.0, 1.0]), min_size=n, max_size=n),
        },
    )

    def field_defect(obj: dict, which: int, data: st.DataObject) -> bytes:
        obj = dict(obj)
        if which == 0:
            obj["seq"] = data.draw(bad_seq)
        elif which == 1:
            del obj["seq"]
        elif which == 2:
            obj["sensors"] = data.draw(_bad_vector(unit, bad_unit, m, max_payload))
        elif which == 3:
            obj["rewards"] = data.draw(
                _bad_vector(st.floats(-1, 1), bad_reward_entry, k, max_payload)
            )
        elif which == 4:
            obj["actions"] = data.draw(
                _bad_vector(st.sampled_from([0, 1]), bad_binary, n, max_payload)
            )
        elif which == 5:  # rewards without sensors
            del obj["sensors"]
            obj["rewards"] = [0.0] * k
        elif which == 6:  # neither sensors nor actions
            obj = {"seq": obj["seq"]}
        elif which == 7:
            key = data.draw(unknown_field.filter(lambda s: s not in obj))
            obj[key] = data.draw(st.one_of(msg_int, st.text(max_size=5), st.none()))
        elif which == 8:  # complete a step that was never observed
            obj = {"seq": data.draw(st.integers(last_seq + 1, _MAX_SEQ)), "actions": [0] * n}
        elif which == 9:  # nesting msgpack accepts, in a vector field
            depth = data.draw(inner_depth)
            name = data.draw(st.sampled_from(["sensors", "rewards", "actions"]))
            obj.pop(name, None)
            return with_raw_field(obj, name, deep_bytes(depth))
        return codec.encode(obj)

    inner = st.builds(field_defect, base, st.sampled_from(range(10)), st.data())
    return _frame(inner, max_payload)


# ---------------------------------------------------------------------- rewards
def bad_reward(k: int, names: list[str], *, max_payload: int) -> st.SearchStrategy[Put]:
    base = st.fixed_dictionaries(
        {
            "channel": st.one_of(st.integers(0, k - 1), st.sampled_from(names)),
            "value": st.floats(-1e6, 1e6),
        },
        optional={"source": st.text(max_size=20)},
    )
    bad_channel = st.one_of(
        st.integers(-(2**63), -1),
        st.integers(k, 2**64 - 1),
        st.floats(),
        st.booleans(),
        st.none(),
        st.just(""),
        st.text(max_size=10).filter(lambda s: s not in names),
        st.lists(st.integers(0, 1), max_size=2),
        st.binary(max_size=4),
    )
    bad_value = st.one_of(
        non_finite,
        st.booleans(),
        st.none(),
        st.text(max_size=8),
        st.binary(max_size=4),
        st.lists(st.floats(0, 1), max_size=2),
        st.dictionaries(st.text(max_size=2), msg_int, max_size=2),
    )
    bad_source = st.one_of(
        msg_int,
        st.floats(),
        st.booleans(),
        st.binary(max_size=4),
        st.lists(st.text(max_size=2), max_size=2),
        st.text(min_size=257, max_size=400),
    )

    def field_defect(obj: dict, which: int, data: st.DataObject) -> bytes:
        obj = dict(obj)
        if which == 0:
            obj["channel"] = data.draw(bad_channel)
        elif which == 1:
            obj["value"] = data.draw(bad_value)
        elif which == 2:
            obj["source"] = data.draw(bad_source)
        elif which == 3:
            del obj[data.draw(st.sampled_from(["channel", "value"]))]
        elif which == 4:
            key = data.draw(unknown_field.filter(lambda s: s not in obj))
            obj[key] = 1
        elif which == 5:
            return with_raw_field({"channel": 0}, "value", deep_bytes(data.draw(inner_depth)))
        return codec.encode(obj)

    inner = st.builds(field_defect, base, st.sampled_from(range(6)), st.data())
    return _frame(inner, max_payload)


# ---------------------------------------------------------------------- queries
def _query_frame(inner: st.SearchStrategy[Query], max_payload: int) -> st.SearchStrategy[Query]:
    return st.one_of(
        inner,
        inner,
        inner,  # the richest kind: drawn most often
        junk_bytes.map(lambda b: Query(b, "junk bytes")),
        top_level_not_map.map(lambda b: Query(b, "not a map")),
        non_string_keys.map(lambda b: Query(b, "non-string keys")),
        st.integers(MSGPACK_DEPTH + 1, max_payload - 1).map(
            lambda d: Query(deep_bytes(d), "nested beyond msgpack's limit")
        ),
        oversized(max_payload).map(lambda b: Query(b, "oversized", frozenset({"too_large"}))),
    )


def bad_predict(m: int, *, max_payload: int) -> st.SearchStrategy[Query]:
    bad_outcomes = st.one_of(
        msg_int,
        st.floats(),
        st.text(max_size=5),
        st.binary(max_size=3),
        st.lists(st.booleans(), max_size=2),
    )
    bad_ms = st.one_of(
        st.integers(-(2**63), -1),
        st.integers(_MAX_SEQ + 1, 2**64 - 1),
        st.floats(),
        st.booleans(),
        st.text(max_size=5),
        st.lists(msg_int, max_size=2),
    )
    base = st.fixed_dictionaries(
        {}, optional={"sensors": st.lists(unit, min_size=m, max_size=m), "outcomes": st.booleans()}
    )

    def field_defect(obj: dict, which: int, data: st.DataObject) -> Query:
        obj = dict(obj)
        if which == 0:
            obj["sensors"] = data.draw(_bad_vector(unit, bad_unit, m, max_payload))
        elif which == 1:
            obj["min_seq"] = data.draw(bad_ms)
        elif which == 2:
            obj["timeout_ms"] = data.draw(bad_ms)
        elif which == 3:
            obj["outcomes"] = data.draw(bad_outcomes)
        elif which == 4:
            key = data.draw(unknown_field.filter(lambda s: s not in obj))
            obj[key] = 0
        elif which == 5:
            raw = with_raw_field(
                obj | {"outcomes": False}, "sensors", deep_bytes(data.draw(inner_depth))
            )
            return Query(raw, "nested sensors")
        return Query(codec.encode(obj), f"predict field {which}")

    inner = st.builds(field_defect, base, st.sampled_from(range(6)), st.data())
    return _query_frame(inner, max_payload)


def bad_info(*, max_payload: int) -> st.SearchStrategy[Query]:
    """``info`` takes no field: any non-empty map is invalid."""
    nonempty = st.dictionaries(
        st.text(max_size=10),
        st.one_of(msg_int, st.none(), st.text(max_size=5)),
        min_size=1,
        max_size=4,
    )
    return _query_frame(nonempty.map(lambda d: Query(codec.encode(d), "info field")), max_payload)


def bad_admin(
    op: str, *, real_names: list[str], max_payload: int, max_features: int
) -> st.SearchStrategy[Query]:
    """An admin request that must fail (and so never create, delete or snapshot anything).

    Names are ghost names ("fz...") or, with another defect, the real instances' names.
    """
    # Not None: a snapshot request with ``name: nil`` means "all instances" (valid).
    bad_name = st.one_of(
        st.text(max_size=70).filter(lambda s: not keys.NAME_PATTERN.fullmatch(s)),
        msg_int,
        st.floats(),
        st.booleans(),
        # (pydantic's lax mode reads bytes as text)
        st.binary(max_size=5).filter(
            lambda b: not keys.NAME_PATTERN.fullmatch(b.decode("utf-8", "replace"))
        ),
        st.lists(st.text(max_size=3), max_size=2),
    )
    unknown = unknown_field.filter(
        lambda s: (
            s
            not in {
                "name",
                "n_features",
                "n_actions",
                "n_rewards",
                "reward_names",
                "params",
                "preset",
            }
        )
    )
    if op == "list":
        inner = st.dictionaries(st.text(max_size=8), msg_int, min_size=1, max_size=3).map(
            lambda d: Query(codec.encode(d), "list field")
        )
        return _query_frame(inner, max_payload)
    if op == "import":  # never a valid export: nothing can be created
        not_export = st.one_of(
            st.binary(max_size=200),
            st.text(max_size=20),
            msg_int,
            st.none(),
            st.just(b"FNCX\x01\x00\x00\x00" + bytes(20)),
        )
        inner = st.one_of(
            st.tuples(st.one_of(ghost_name, st.sampled_from(real_names)), not_export).map(
                lambda t: Query(codec.encode({"name": t[0], "data": t[1]}), "not an export")
            ),
            bad_name.map(lambda n: Query(codec.encode({"name": n, "data": b""}), "bad name")),
            ghost_name.map(lambda n: Query(codec.encode({"name": n}), "no data")),
            st.tuples(ghost_name, unknown.filter(lambda s: s != "data")).map(
                lambda t: Query(codec.encode({"name": t[0], "data": b"", t[1]: 1}), "unknown field")
            ),
        )
        return _query_frame(inner, max_payload)
    if op == "fork":  # a bad source, a bad or taken target: nothing can be created
        inner = st.one_of(
            st.tuples(ghost_name, ghost_name)
            .filter(lambda t: t[0] != t[1])
            .map(
                lambda t: Query(
                    codec.encode({"name": t[0], "as": t[1]}),
                    "unknown source",
                    frozenset({"not_found"}),
                )
            ),
            st.tuples(st.sampled_from(real_names), st.one_of(bad_name, st.none())).map(
                lambda t: Query(codec.encode({"name": t[0], "as": t[1]}), "bad target")
            ),
            st.sampled_from(real_names).map(
                lambda n: Query(codec.encode({"name": n, "as": n}), "target is the source")
            ),
            st.tuples(st.sampled_from(real_names), st.sampled_from(real_names))
            .filter(lambda t: t[0] != t[1])
            .map(
                lambda t: Query(
                    codec.encode({"name": t[0], "as": t[1]}), "target exists", frozenset({"exists"})
                )
            ),
            bad_name.map(lambda n: Query(codec.encode({"name": n, "as": "fzx"}), "bad name")),
            st.tuples(st.sampled_from(real_names), unknown.filter(lambda s: s != "as")).map(
                lambda t: Query(codec.encode({"name": t[0], "as": "fzx", t[1]: 1}), "unknown field")
            ),
        )
        return _query_frame(inner, max_payload)
    if op == "move":  # to no live service, to itself, or malformed: nothing moves
        inner = st.one_of(
            st.tuples(st.one_of(ghost_name, st.sampled_from(real_names)), ghost_name).map(
                lambda t: Query(
                    codec.encode({"name": t[0], "to": t[1]}),
                    "no such service",
                    frozenset({"not_found"}),
                )
            ),
            st.sampled_from(real_names).map(
                lambda n: Query(codec.encode({"name": n, "to": "fuzz"}), "to itself")
            ),
            st.tuples(st.sampled_from(real_names), st.one_of(bad_name, st.none())).map(
                lambda t: Query(codec.encode({"name": t[0], "to": t[1]}), "bad to")
            ),
            bad_name.map(lambda n: Query(codec.encode({"name": n, "to": "fzsvc"}), "bad name")),
            st.tuples(st.sampled_from(real_names), unknown.filter(lambda s: s != "to")).map(
                lambda t: Query(
                    codec.encode({"name": t[0], "to": "fzsvc", t[1]: 1}), "unknown field"
                )
            ),
        )
        return _query_frame(inner, max_payload)
    if op == "receive":  # never a whole valid export: nothing can be created
        base = {"transfer": "fzt", "from": "fzsvc", "part": 0, "parts": 1}
        inner = st.one_of(
            st.tuples(ghost_name, st.binary(min_size=1, max_size=200)).map(
                lambda t: Query(
                    codec.encode({**base, "name": t[0], "data": t[1]}), "last part, not an export"
                )
            ),
            ghost_name.map(
                lambda n: Query(
                    codec.encode({**base, "name": n, "part": 1, "parts": 2, "data": b"x"}),
                    "a part before part 0",
                )
            ),
            st.tuples(ghost_name, st.one_of(st.text(max_size=5), msg_int, st.none())).map(
                lambda t: Query(codec.encode({**base, "name": t[0], "data": t[1]}), "data not bin")
            ),
            bad_name.map(
                lambda n: Query(codec.encode({**base, "name": n, "data": b"x"}), "bad name")
            ),
        )
        return _query_frame(inner, max_payload)
    if op == "tail":  # nothing is arriving under these names
        inner = st.one_of(
            ghost_name.map(
                lambda n: Query(
                    codec.encode({"transfer": "fzt", "name": n, "records": [b"\x80"]}),
                    "nothing arriving",
                    frozenset({"not_found"}),
                )
            ),
            st.tuples(ghost_name, st.one_of(st.text(max_size=5), msg_int, st.none())).map(
                lambda t: Query(
                    codec.encode({"transfer": "fzt", "name": t[0], "records": t[1]}), "bad records"
                )
            ),
            bad_name.map(lambda n: Query(codec.encode({"name": n, "records": []}), "bad name")),
        )
        return _query_frame(inner, max_payload)
    if op == "activate":  # nothing is arriving under these names
        inner = st.one_of(
            st.one_of(ghost_name, st.sampled_from(real_names)).map(
                lambda n: Query(
                    codec.encode({"transfer": "fzt", "name": n}),
                    "nothing arriving",
                    frozenset({"not_found"}),
                )
            ),
            bad_name.map(lambda n: Query(codec.encode({"transfer": "t", "name": n}), "bad name")),
        )
        return _query_frame(inner, max_payload)
    if op == "follow":  # by no live service, by itself, or malformed: nothing follows
        inner = st.one_of(
            st.tuples(st.one_of(ghost_name, st.sampled_from(real_names)), ghost_name).map(
                lambda t: Query(
                    codec.encode({"name": t[0], "by": t[1]}),
                    "no such service",
                    frozenset({"not_found"}),
                )
            ),
            st.sampled_from(real_names).map(
                lambda n: Query(codec.encode({"name": n, "by": "fuzz"}), "by itself")
            ),
            st.tuples(st.sampled_from(real_names), bad_name).map(
                lambda t: Query(codec.encode({"name": t[0], "by": t[1]}), "bad by")
            ),
            bad_name.map(lambda n: Query(codec.encode({"name": n, "by": "fzsvc"}), "bad name")),
            st.tuples(st.sampled_from(real_names), unknown.filter(lambda s: s != "by")).map(
                lambda t: Query(
                    codec.encode({"name": t[0], "by": "fzsvc", t[1]: 1}), "unknown field"
                )
            ),
        )
        return _query_frame(inner, max_payload)
    if op == "replicate":  # no copy is followed here: nothing applies
        base = {"from": "fzsvc", "transfer": "fzt", "first": 1, "records": []}
        inner = st.one_of(
            st.tuples(
                st.one_of(ghost_name, st.sampled_from(real_names)), st.binary(max_size=20)
            ).map(
                lambda t: Query(
                    codec.encode({**base, "name": t[0], "records": [t[1]]}),
                    "no copy here (or served here)",
                    frozenset({"not_found", "conflict"}),
                )
            ),
            st.tuples(ghost_name, st.one_of(st.text(max_size=5), msg_int, st.none())).map(
                lambda t: Query(
                    codec.encode({**base, "name": t[0], "records": t[1]}), "bad records"
                )
            ),
            st.tuples(ghost_name, st.one_of(st.integers(-5, 0), st.text(max_size=3))).map(
                lambda t: Query(codec.encode({**base, "name": t[0], "first": t[1]}), "bad first")
            ),
            bad_name.map(lambda n: Query(codec.encode({**base, "name": n}), "bad name")),
        )
        return _query_frame(inner, max_payload)
    if op in ("unfollow", "promote"):  # no copy is followed here
        fields = {"from": "fzsvc"} if op == "unfollow" else {}
        inner = st.one_of(
            bad_name.map(lambda n: Query(codec.encode({"name": n, **fields}), "bad name")),
            st.tuples(st.sampled_from(real_names), unknown.filter(lambda s: s != "from")).map(
                lambda t: Query(codec.encode({"name": t[0], **fields, t[1]: 1}), "unknown field")
            ),
        )
        if op == "promote":
            inner = st.one_of(
                inner,
                st.one_of(ghost_name, st.sampled_from(real_names)).map(
                    lambda n: Query(
                        codec.encode({"name": n}),
                        "no copy here (or served here)",
                        frozenset({"not_found", "conflict"}),
                    )
                ),
            )
        return _query_frame(inner, max_payload)
    if op in ("delete", "snapshot", "export", "checksum"):
        inner = st.one_of(
            bad_name.map(lambda n: Query(codec.encode({"name": n}), "bad name")),
            ghost_name.map(
                lambda n: Query(codec.encode({"name": n}), "unknown name", frozenset({"not_found"}))
            ),
            st.tuples(st.sampled_from(real_names), unknown).map(
                lambda t: Query(codec.encode({"name": t[0], t[1]: 1}), "unknown field")
            ),
        )
        if op != "snapshot":  # (snapshot: no name or nil is "all")
            inner = st.one_of(
                inner,
                st.just(Query(codec.encode({}), "no name")),
                st.just(Query(codec.encode({"name": None}), "nil name")),
            )
        return _query_frame(inner, max_payload)
    assert op == "create"
    spec = st.fixed_dictionaries(
        {"name": ghost_name, "n_features": st.integers(1, 8), "n_actions": st.integers(1, 4)},
        optional={"n_rewards": st.just(1), "preset": st.just("naive-cartographer")},
    )
    # Not even what pydantic's lax mode turns into an int ("3", b"3", 3.0, "1_000").
    not_int = st.one_of(
        st.floats().filter(lambda v: not (math.isfinite(v) and v == int(v))),
        st.text(max_size=5).filter(lambda s: not _numeric(s)),
        st.binary(max_size=3).filter(lambda b: not _numeric(b.decode("utf-8", "replace"))),
        st.none(),
        st.lists(msg_int, max_size=2),
    )

    def defect(obj: dict, which: int, data: st.DataObject) -> Query:
        obj = dict(obj)
        codes = frozenset({"invalid"})
        if which == 0:
            obj["name"] = data.draw(bad_name)
        elif which == 1:
            field_ = data.draw(st.sampled_from(["n_features", "n_actions", "n_rewards"]))
            obj[field_] = data.draw(st.one_of(not_int, st.integers(-(2**63), 0)))
        elif which == 2:
            obj["n_features"] = data.draw(st.integers(max_features + 1, 2**63))
            codes = frozenset({"too_large"})
        elif which == 3:
            del obj[data.draw(st.sampled_from(["name", "n_features", "n_actions"]))]
        elif which == 4:
            k = obj.get("n_rewards", 1)
            obj["reward_names"] = data.draw(
                st.one_of(
                    st.lists(st.text(min_size=1, max_size=4), unique=True).filter(
                        lambda v: len(v) != k
                    ),
                    st.just([""] * k),
                    not_a_list.filter(lambda v: not isinstance(v, dict)),
                )
            )
        elif which == 5:
            obj["preset"] = data.draw(
                st.one_of(
                    st.text(max_size=20).filter(lambda s: s != "naive-cartographer"),
                    msg_int,
                    st.booleans(),
                    st.lists(st.text(max_size=2), max_size=2),
                )
            )
        elif which == 6:
            obj["params"] = data.draw(
                st.one_of(
                    st.dictionaries(
                        st.from_regex(r"\Azz_[a-z]{1,8}\Z"), st.floats(0, 1), min_size=1, max_size=3
                    ),
                    not_a_list.filter(lambda v: not isinstance(v, dict)),
                    st.lists(msg_int, max_size=2),
                )
            )
        elif which == 7:
            obj[data.draw(unknown)] = data.draw(st.one_of(msg_int, st.text(max_size=4)))
        elif which == 8:  # a valid spec under an existing name
            obj["name"] = data.draw(st.sampled_from(real_names))
            codes = frozenset({"exists"})
        return Query(codec.encode(obj), f"create defect {which}", codes)

    inner = st.builds(defect, spec, st.sampled_from(range(9)), st.data())
    return _query_frame(inner, max_payload)


#: A key chunk Zenoh may accept that is not a legal instance name.
bad_chunk = st.text(
    alphabet=st.characters(blacklist_characters="/#?$*", blacklist_categories=("Cs",)),
    min_size=1,
    max_size=80,
).filter(lambda s: not keys.NAME_PATTERN.fullmatch(s) and not s.startswith("@"))


# ---------------------------------------------------------------------- events
class EventLog:
    """Counts decoded events by ``(where, kind, topic, code)``; ``where`` is the instance name,
    or ``"@service"`` for ``<prefix>/@events/<id>``. Events that break the event schema
    are kept in ``malformed``."""

    def __init__(self, session: zenoh.Session, service_id: str) -> None:
        self._cond = threading.Condition()
        self.counts: Counter = Counter()
        self.malformed: list = []
        self.samples: list[dict] = []  # the last few, for failure messages
        self._subs = [
            session.declare_subscriber("fnc/*/events", self._on),
            session.declare_subscriber(keys.service_events(service_id), self._on),
        ]

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        where = "@service" if "/@events/" in key else key.split("/")[1]
        try:
            obj = codec.decode(sample.payload.to_bytes())
        except FncError:
            obj = None
        with self._cond:
            if not isinstance(obj, dict) or not isinstance(obj.get("reason"), str):
                self.malformed.append((key, obj))
            else:
                self.counts[(where, obj.get("kind"), obj.get("topic"), obj.get("code"))] += 1
                self.samples = (self.samples + [dict(obj, _key=key)])[-20:]
            self._cond.notify_all()

    def relevant(self) -> Counter:
        """Every count except the ``durable`` progress events."""
        with self._cond:
            return Counter({k: v for k, v in self.counts.items() if k[1] != "durable"})

    def wait_for(self, expected: Counter, *, timeout: float = 15.0) -> Counter:
        """Wait until every expected count is reached, or as many events as expected
        arrived but some of the wrong kind (the daemon answered a message wrongly: no
        point waiting on), or the deadline; returns the counts seen."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                got = Counter({k: v for k, v in self.counts.items() if k[1] != "durable"})
                if all(got[k] >= v for k, v in expected.items()) or (
                    got - expected and got.total() >= expected.total()
                ):
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    return got
                self._cond.wait(left)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
