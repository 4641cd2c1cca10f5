"""The golden vectors of ``protocol/golden/`` (SPEC section 14): each decodes to its
``decoded`` form, is rebuilt to the same bytes by the project's builders, and a real
daemon, sent the message vectors' exact bytes over raw Zenoh, reaches every documented
outcome and answers the reply and event vectors (volatile fields: presence only)."""

from __future__ import annotations

import importlib.util
import re
import sys

import pytest
import zenoh
from support.daemon import REPO_ROOT, start_daemon

from protocol import codec, keys


def _tool():
    spec = importlib.util.spec_from_file_location("golden_tool", REPO_ROOT / "tools" / "golden.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["golden_tool"] = mod
    spec.loader.exec_module(mod)
    return mod


golden = _tool()
VECTORS = golden.load()
SPEC = (REPO_ROOT / "protocol" / "SPEC.md").read_text(encoding="utf-8")


def _types(obj):
    """The msgpack family of every value, to compare 1 with 1.0 (== cannot)."""
    if isinstance(obj, dict):
        return {k: _types(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_types(v) for v in obj]
    return type(obj).__name__


def test_there_are_vectors():
    assert len(VECTORS) >= 40


@pytest.mark.parametrize("name", sorted(VECTORS))
def test_vector_decodes_to_its_decoded_form(name):
    v = VECTORS[name]
    data = bytes.fromhex(v["hex"])
    got = codec.decode(data)
    want = golden.from_tagged(v["decoded"])
    assert got == want
    assert _types(got) == _types(want)
    if isinstance(got, dict):
        assert list(got) == list(want)  # key order
    # Python floats pack as float 64 only and str as str: equal bytes mean every float
    # of the vector is float 64 and every string str (SPEC 1).
    assert codec.encode(want) == data


@pytest.mark.parametrize("name", sorted(VECTORS))
def test_vector_is_rebuilt_by_the_builders(name):
    assert golden.rebuild(VECTORS[name]).hex() == VECTORS[name]["hex"]


def _section(number: int) -> str:
    start = SPEC.index(f"\n## {number}. ")
    return SPEC[start : SPEC.index("\n## ", start + 1)]


def test_every_event_kind_and_admin_op_of_the_spec_has_a_vector():
    kinds = set(re.findall(r"^\| `([a-z_]+)`", _section(7), re.M))
    assert {"rejected", "storage", "gap", "conflict", "writer", "durable"} <= kinds
    have = {
        golden.from_tagged(v["decoded"])["kind"] for v in VECTORS.values() if v["kind"] == "event"
    }
    assert kinds <= have, kinds - have
    for op in keys.ADMIN_OPS:
        assert f"admin-{op}-request" in VECTORS and f"admin-{op}-reply" in VECTORS
    for name in (
        "step-observe",
        "step-complete",
        "step-full",
        "step-stream",
        "reward",
        "reward-at-seq",
        "reward-stream",
        "predict-request",
        "predict-reply",
        "info-request",
        "info-reply",
        "info-request-writer",
        "info-reply-writer",
        "error-reply",
    ):
        assert name in VECTORS, name


def test_the_spec_lists_every_vector():
    listed = set(re.findall(r"`([a-z0-9-]+)\.json`", _section(14)))
    assert listed == set(VECTORS), (sorted(set(VECTORS) - listed), sorted(listed - set(VECTORS)))


def test_a_real_daemon_gives_the_golden_vectors(tmp_path):
    d = start_daemon(tmp_path / "data", service_id=golden.SERVICE_ID)
    try:
        with zenoh.open(d.client_config()) as session:
            got = golden.capture(session, d.proc.pid, d.data_dir)
    finally:
        if d.running:
            d.stop()
    assert golden.differences(VECTORS, got) == []
    exact = [
        n
        for n, v in VECTORS.items()
        if v["daemon"] and v["kind"] != "message" and not v["volatile"]
    ]
    assert {"predict-reply", "predict-reply-what-if", "error-reply", "event-writer"} <= set(exact)
    for name in exact:
        assert got[name]["hex"] == VECTORS[name]["hex"], name


def test_the_byte_listings_of_the_spec_are_the_golden_bytes():
    listings = re.findall(r"<!-- bytes: ([a-z0-9-]+) -->\s*```\n(.*?)\n```", SPEC, re.S)
    assert listings
    for name, text in listings:
        data = b"".join(
            bytes(tok[1:-1], "utf-8") if tok.startswith('"') else bytes.fromhex(tok)
            for tok in re.findall(r'"[^"]*"|[0-9a-f]+', text)
        )
        assert data.hex() == VECTORS[name]["hex"], name
