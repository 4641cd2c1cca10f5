"""Writer streams and holes on the wire (SPEC section 3 and 4), with raw Zenoh messages.

A stream message (``writer`` + ``n``) is applied only in number order; a gap names where
to resend from; message 0 of another writer takes the instance over; the rest of another
writer's messages are conflicts; and all of it survives a restart (journal replay).
"""

from __future__ import annotations

import time

import zenoh
from support.daemon import start_daemon
from support.wire import Events, admin, info, query, step_publisher, wait_until

from protocol import codec, keys
from protocol.messages import reward_to_wire, step_to_wire

S = [0.5, 0.0, 1.0]


def _step(seq: int, writer: str | None = None, n: int | None = None, **kw) -> bytes:
    return codec.encode(step_to_wire(seq, S, [1.0], [1, 0], writer=writer, n=n, **kw))


def test_stream_gaps_duplicates_takeovers_and_conflicts(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=3, n_actions=2)
            pub = step_publisher(s, "a")
            with Events(s, keys.events("a")) as ev:
                pub.put(_step(0, "w1", 0))
                pub.put(_step(1, "w1", 1))
                pub.put(_step(3, "w1", 3))  # message 2 never arrived
                gap = ev.wait_for(lambda e: e["kind"] == "gap")
                assert gap["code"] == "gap" and gap["writer"] == "w1"
                assert (gap["n"], gap["expected_n"], gap["seq"]) == (3, 2, 3)
                got = info(s, "a")
                assert (got["seq"], got["writer"], got["next_n"]) == (1, "w1", 2)
                pub.put(_step(2, "w1", 2))  # the resend, then the rest again
                pub.put(_step(3, "w1", 3))
                pub.put(_step(1, "w1", 1))  # an old resend: a duplicate, no event
                wait_until(lambda: info(s, "a")["next_n"] == 4, what="next_n 4")
                assert info(s, "a")["counters"]["duplicates"] == 1

                # Message 0 of another writer, on a new step, takes the instance over.
                pub.put(_step(4, "w2", 0))
                took = ev.wait_for(lambda e: e["kind"] == "writer" and e["writer"] == "w2")
                assert (took["writer"], took["previous"], took["seq"]) == ("w2", "w1", 4)
                # The old writer goes on: refused, told who holds the instance.
                pub.put(_step(5, "w1", 4))
                conflict = ev.wait_for(lambda e: e["kind"] == "conflict")
                assert conflict["code"] == "conflict" and conflict["holder"] == "w2"
                assert conflict["writer"] == "w1" and conflict["seq"] == 5
                # A stale message 0 (its step is older than the last) takes nothing over.
                pub.put(_step(2, "w3", 0))
                ev.wait_for(lambda e: e["kind"] == "conflict" and e["writer"] == "w3")
                pub.put(_step(5, "w2", 1))
                # An invalid message uses up its number: the writer goes on after it.
                pub.put(codec.encode({"seq": 6, "sensors": [2.0, 0, 0], "writer": "w2", "n": 2}))
                ev.wait_for(lambda e: e["kind"] == "rejected" and e.get("seq") == 6)
                pub.put(_step(6, "w2", 3))
                wait_until(lambda: info(s, "a")["seq"] == 6, what="seq 6")
            before = info(s, "a")
            assert (before["writer"], before["next_n"]) == ("w2", 4)
            assert before["counters"]["steps"] == 7
        assert d.stop() == 0
        d.restart()
        with zenoh.open(d.client_config()) as s:
            after = info(s, "a")
            # Replay rebuilt the stream exactly: the next message fits, an old one is a dup.
            assert (after["writer"], after["next_n"], after["seq"]) == ("w2", 4, 6)
            pub = step_publisher(s, "a")
            pub.put(_step(6, "w2", 3))
            pub.put(_step(7, "w2", 4))
            wait_until(lambda: info(s, "a")["seq"] == 7, what="seq 7 after the restart")
            assert info(s, "a")["counters"]["duplicates"] == after["counters"]["duplicates"] + 1
    finally:
        if d.running:
            d.stop()


def test_a_raw_step_ends_a_streams_hold(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=3, n_actions=2)
            pub = step_publisher(s, "a")
            with Events(s, keys.events("a")) as ev:
                pub.put(_step(0, "w1", 0))
                pub.put(_step(1))  # no writer: another client mixing in
                pub.put(_step(2, "w1", 1))
                conflict = ev.wait_for(lambda e: e["kind"] == "conflict")
                assert conflict["holder"] is None and conflict["seq"] == 2
            got = info(s, "a")
            assert (got["seq"], got["writer"]) == (1, None)
            with Events(s, keys.events("a")) as ev:
                # An invalid message 0 of a new writer takes the instance over too: said so.
                pub.put(codec.encode({"seq": 2, "sensors": [2.0, 0, 0], "writer": "w9", "n": 0}))
                took = ev.wait_for(lambda e: e["kind"] == "writer")
                assert (took["writer"], took["previous"]) == ("w9", None)
    finally:
        d.stop()


def test_a_resent_invalid_stream_message_is_a_duplicate(tmp_path):
    """SPEC 3.2: for the writer holding the instance, ``n < next_n`` is a duplicate,
    counted, nothing else checked: also when the message was invalid the first time
    (it used up its number then), resent alone, in a batch, or with another seq."""
    d = start_daemon(tmp_path / "data")
    bad = {"seq": 1, "sensors": [2.0, 0, 0], "writer": "w1", "n": 1}  # 2.0: invalid
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=3, n_actions=2)
            pub = step_publisher(s, "a")
            with Events(s, keys.events("a")) as ev:
                pub.put(_step(0, "w1", 0))
                pub.put(codec.encode(bad))
                pub.put(_step(2, "w1", 2))
                ev.wait_for(lambda e: e["kind"] == "rejected")
                wait_until(lambda: info(s, "a")["next_n"] == 3, what="next_n 3")
                before = info(s, "a")["counters"]
                assert before["rejected"] == 1
                resends = [
                    codec.encode(bad),
                    codec.encode({"steps": [bad]}),
                    codec.encode({"steps": [codec.decode(_step(0, "w1", 0)), bad]}),
                    codec.encode({**bad, "seq": 7}),
                ]
                for payload in resends:
                    pub.put(payload)
                pub.put(_step(3, "w1", 3))  # and the stream goes on
                wait_until(lambda: info(s, "a")["next_n"] == 4, what="next_n 4")
                got = info(s, "a")
                assert got["counters"]["rejected"] == before["rejected"]
                assert got["counters"]["duplicates"] == before["duplicates"] + 5
                assert got["seq"] == 3
                time.sleep(0.2)
                assert [e["kind"] for e in ev.items].count("rejected") == 1
        d.restart()  # the same after a replay of the journal
        with zenoh.open(d.client_config()) as s:
            again = info(s, "a")
            assert (again["seq"], again["next_n"]) == (3, 4)
    finally:
        d.stop()


def test_feedback_streams_are_exactly_once_and_report_what_is_durable(tmp_path):
    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            admin(s, "test", "create", name="a", n_features=3, n_actions=2)
            step_publisher(s, "a").put(_step(0))
            pub = s.declare_publisher(
                keys.reward("a"), congestion_control=zenoh.CongestionControl.BLOCK
            )

            def fb(n: int, value: float = 1.0, writer: str = "h1", channel=0) -> None:
                pub.put(codec.encode(reward_to_wire(channel, value, writer=writer, n=n)))

            def stream(writer: str = "h1") -> dict:
                return query(s, keys.info("a"), {"writer": writer})["feedback_stream"]

            with Events(s, keys.events("a")) as ev:
                fb(0)
                fb(1)
                fb(3)
                gap = ev.wait_for(lambda e: e["kind"] == "gap" and e["topic"] == "reward")
                assert (gap["writer"], gap["n"], gap["expected_n"]) == ("h1", 3, 2)
                fb(2)
                fb(3)
                fb(1)  # a resend: counted, not applied
                fb(4, channel="nosuch")  # refused, but its number is used up
                ev.wait_for(lambda e: e["kind"] == "rejected" and e["topic"] == "reward")
                fb(0, writer="h2")  # another person: a stream of its own
                wait_until(lambda: stream()["durable"] == 5, what="h1 durable")
            assert stream() == {"writer": "h1", "next": 5, "durable": 5, "waiting": 0}
            assert stream("h2")["next"] == 1 and stream("nobody")["next"] == 0
            counters = info(s, "a")["counters"]
            assert (counters["feedback"], counters["feedback_duplicates"]) == (5, 1)
        assert d.stop() == 0
        d.restart()
        with zenoh.open(d.client_config()) as s:
            got = query(s, keys.info("a"), {"writer": "h1"})["feedback_stream"]
            assert got == {"writer": "h1", "next": 5, "durable": 5, "waiting": 0}
    finally:
        if d.running:
            d.stop()


def test_a_delete_answers_what_waited_on_the_instance_and_snapshot_all_survives_a_failure(tmp_path):
    """A predict waiting for a step of a deleted instance is not answered by a new one of
    the same name; rewards that waited get an event; one instance whose snapshot fails
    does not stop a snapshot of all (found by an outside attack)."""
    import os
    import threading

    from protocol.errors import NotFoundError

    d = start_daemon(tmp_path / "data")
    try:
        with zenoh.open(d.client_config()) as s:
            for name in ("a", "b"):
                admin(s, "test", "create", name=name, n_features=3, n_actions=2)
            result: list = []

            def waiting_predict() -> None:
                try:
                    result.append(query(s, keys.predict("a"), {"min_seq": 5}, timeout=8))
                except Exception as exc:  # noqa: BLE001 - the test looks at what it is
                    result.append(exc)

            thread = threading.Thread(target=waiting_predict)
            thread.start()
            time.sleep(0.3)
            with Events(s, keys.events("a")) as ev:
                pub = s.declare_publisher(
                    keys.reward("a"), congestion_control=zenoh.CongestionControl.BLOCK
                )
                pub.put(codec.encode(reward_to_wire(0, 1.0, at_seq=3)))
                wait_until(lambda: info(s, "a")["counters"]["feedback"] == 0, what="sent")
                time.sleep(0.2)
                admin(s, "test", "delete", name="a")
                gone = ev.wait_for(
                    lambda e: e["kind"] == "unknown_instance" or e.get("code") == "not_found"
                )
                assert "deleted while the reward waited" in gone["reason"]
            admin(s, "test", "create", name="a", n_features=3, n_actions=2)
            step_publisher(s, "a").put(_step(6))
            thread.join(timeout=10)
            assert isinstance(result[0], NotFoundError), result
            assert "deleted while the predict waited" in str(result[0])
            # One instance's snapshot cannot be written (a directory where its next
            # snapshot file goes: root ignores permissions); the other's still is.
            b = tmp_path / "data" / "b"
            names = [p.name for p in b.iterdir() if p.name.startswith("snapshot-")]
            gen = max(int(n.split("-")[1].split(".")[0]) for n in names) + 1
            blocker = b / f"snapshot-{gen:010d}.fncs"
            blocker.mkdir()
            try:
                reply = admin(s, "test", "snapshot")
            finally:
                os.rmdir(blocker)
            assert [r["name"] for r in reply["snapshots"]] == ["a"]
            assert [(e["name"], e["error"]) for e in reply["errors"]] == [("b", "storage")]
    finally:
        if d.running:
            d.stop()
