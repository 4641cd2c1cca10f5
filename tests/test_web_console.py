"""The feedback console in a real browser: ``fnc-feedback --web`` against a real daemon,
driven through headless Chromium (Playwright with the system's ``chromium``).

Every rating made on the page (buttons, keys, the value form) must change the model
exactly as the same rating sent in process: the daemon's model bytes equal those of an
in-process Cartographer fed the same steps and the same ratings with the trace of the
step each one rated (``at_seq``), and its predictions equal bit for bit.
"""

from __future__ import annotations

import http.client
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
import zenoh
from support.daemon import REPO_ROOT, Daemon, client_env, free_port
from support.web import chromium, start_console

from clients import AdminClient, AgentClient
from fnc_service.model import Cartographer
from fnc_service.storage.store import read_snapshot
from protocol import codec, keys

M, N, K = 6, 2, 2
WAIT = 60_000  # ms: what the page may take to show something on a loaded machine
NAMES = ["task", "human"]  # channel 0: the task's reward in the steps; 1: the person
pytestmark = pytest.mark.slow


class _Twin:
    """The in-process model, fed what the daemon gets, keeping each step's trace."""

    def __init__(self) -> None:
        self.model = Cartographer(n_features=M, n_actions=N, n_rewards=K, reward_boost=False)
        self.traces: dict[int, tuple] = {}
        self.rng = np.random.default_rng(7)

    def step(self, agent: AgentClient) -> int:
        s = ((self.rng.random(M) < 0.5) * self.rng.random(M)).round(3)
        r = [float(self.rng.normal()), None]
        a = (self.rng.random(N) < 0.5).astype(int)
        seq = agent.step(s, r, a)
        self.last_sensors = s
        self.model.observe(s, r)
        self.model.act(a)
        self.traces[seq] = self.model.trace()
        return seq

    def rate(self, value: float, at_seq: int) -> None:
        self.model.feedback_trace(1, value, *self.traces[at_seq])


def _create(daemon: Daemon, name: str = "pet") -> None:
    # reward_boost off: a rating races the agent's next steps, and a boosted rate depends
    # on the occupancy those steps raise, so the daemon's model would equal the twin's
    # only when the rating landed before them. Unboosted, a rating on the human channel
    # (which the steps leave absent) commutes with the steps.
    with AdminClient(connect=daemon.endpoint) as admin:
        admin.create(
            name,
            n_features=M,
            n_actions=N,
            n_rewards=K,
            reward_names=NAMES,
            params={"reward_boost": False},
        )


def _check_model(daemon: Daemon, twin: _Twin, name: str = "pet") -> dict:
    with AdminClient(connect=daemon.endpoint) as admin:
        [record] = admin.snapshot(name)
        p = admin.predict(name, outcomes=False)
        info = admin.info(name)
    blob = read_snapshot(Path(record["path"]), record["generation"])[0]
    assert blob == twin.model.to_bytes()
    want = twin.model.predict()
    np.testing.assert_array_equal(p.rewards, want.rewards)
    np.testing.assert_array_equal(p.uncertainties, want.uncertainties)
    return info


def _open(browser, console, name: str = "pet"):
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    page.set_default_timeout(WAIT)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url + f"?name={name}")
    page.wait_for_function("() => window.fncChart !== undefined", timeout=WAIT)
    return page, errors


def _wait_target(page, seq: int) -> None:
    page.wait_for_function(
        "s => document.getElementById('target-seq').textContent === s", arg=str(seq), timeout=WAIT
    )


def _wait_ratings(page, status: str, count: int, timeout: float = WAIT) -> None:
    page.wait_for_function(
        '([st, n]) => document.querySelectorAll(`#ratings li[data-status="${st}"]`).length === n',
        arg=[status, count],
        timeout=timeout,
    )


def test_clicks_and_keys_change_the_model_exactly_as_ratings_sent_in_process(daemon, tmp_path):
    """Each rating names the step it rates: the newest (and the agent goes on at once,
    so the rating races the next steps) or an older one picked by clicking its row."""
    _create(daemon)
    twin = _Twin()
    # (how, what, value, pin): the buttons, every documented key, and the value form;
    # pin: rate the step 2 back, clicked in the table (Esc goes back to the newest).
    ratings = [
        ("click", "#rate-plus", 1.0, False),
        ("key", "ArrowDown", -1.0, True),
        ("key", "0", 0.0, False),
        ("click", "#rate-minus", -1.0, True),
        ("key", "1", 1.0, False),
        ("key", "-", -1.0, True),
        ("key", "ArrowUp", 1.0, False),
        ("key", "+", 1.0, True),
        ("form", "0.25", 0.25, False),
        ("click", "#rate-zero", 0.0, True),
        ("form", "-3e-2", -0.03, True),
    ]
    with (
        start_console(daemon.endpoint) as console,
        chromium() as browser,
        AgentClient("pet", connect=daemon.endpoint) as agent,
    ):
        page, errors = _open(browser, console)
        page.select_option("#channel", "1")
        page.locator("#channel").evaluate(
            "e => e.blur()"
        )  # keys typed into a select are not ratings
        for i, (how, what, value, pin) in enumerate(ratings):
            for _ in range(3):
                seq = twin.step(agent)
            _wait_target(page, seq)  # the step on screen is the one rated
            if pin:
                seq -= 2
                page.click(f"#steps tr[data-seq='{seq}']")
                _wait_target(page, seq)
            if how == "click":
                page.click(what)
            elif how == "key":
                page.keyboard.press(what)
            else:
                page.fill("#value", what)
                page.click("#send")
            twin.rate(value, seq)
            if pin:
                page.keyboard.press("Escape")
            for _ in range(2):  # racing the rating
                twin.step(agent)
            page.wait_for_function(
                "n => document.querySelectorAll('#ratings li:not([data-status=\"pending\"])')"
                ".length === n",
                arg=i + 1,
                timeout=WAIT,
            )
        agent.flush()
        _wait_ratings(page, "durable", len(ratings))
        shown = page.eval_on_selector_all("#ratings li", "els => els.map(e => e.textContent)")
        assert errors == []
    info = _check_model(daemon, twin)
    assert info["counters"]["feedback"] == len(ratings)
    assert all("human" in line for line in shown)
    assert console.stop() == 0, console.stderr


def test_a_row_pressed_while_new_steps_arrive_is_the_one_pinned(daemon):
    """The rows shift under the pointer as steps stream in: the row pressed is pinned,
    even when the table is redrawn before the button comes up (a click on a replaced
    row would be lost)."""
    _create(daemon)
    twin = _Twin()
    with (
        start_console(daemon.endpoint) as console,
        chromium() as browser,
        AgentClient("pet", connect=daemon.endpoint) as agent,
    ):
        page, errors = _open(browser, console)
        for _ in range(4):
            seq = twin.step(agent)
        _wait_target(page, seq)
        pressed = seq - 2
        box = page.locator(f"#steps tr[data-seq='{pressed}']").bounding_box()
        assert box is not None
        page.mouse.move(box["x"] + 5, box["y"] + box["height"] / 2)
        page.mouse.down()
        newest = twin.step(agent)  # redraws the table: every row moves down one
        page.wait_for_selector(f"#steps tr[data-seq='{newest}']")
        page.mouse.up()
        _wait_target(page, pressed)
        assert page.locator("#target-mode").text_content() == "(pinned: Esc follows the newest)"
        page.keyboard.press("Escape")
        _wait_target(page, newest)
        assert errors == []
    assert console.stop() == 0, console.stderr


def test_the_chart_and_the_steps_follow_an_agent_as_it_streams(daemon, tmp_path):
    _create(daemon)
    twin = _Twin()
    seen: list[int] = []
    with (
        start_console(daemon.endpoint) as console,
        chromium() as browser,
        AgentClient("pet", connect=daemon.endpoint) as agent,
    ):
        page, errors = _open(browser, console)
        done = threading.Event()
        last: list[int] = []

        def stream() -> None:
            try:
                for _ in range(200):  # ~10 s at 20 steps a second
                    last.append(twin.step(agent))
                    time.sleep(0.05)
            finally:
                done.set()

        thread = threading.Thread(target=stream)
        thread.start()
        draws = []
        while not done.is_set():
            got = page.evaluate(
                "() => [window.fncChart.seq, "
                "Number(document.getElementById('chart').dataset.draws)]"
            )
            if got[0] is not None and (not seen or got[0] != seen[-1]):
                seen.append(got[0])
                draws.append(got[1])
            time.sleep(0.15)
        thread.join()
        agent.flush()
        final = last[-1]
        page.wait_for_function("s => window.fncChart.seq === s", arg=final, timeout=WAIT)
        drawn = page.evaluate("() => window.fncChart")
        with AdminClient(connect=daemon.endpoint) as admin:
            p = admin.predict("pet", outcomes=False)
        # The newest step's row shows what the agent sent.
        row = page.text_content(f"#steps tr[data-seq='{final}']")
        # A step the daemon refuses shows in the events feed.
        with zenoh.open(daemon.client_config()) as session:
            session.put(keys.step("pet"), codec.encode({"seq": final + 1, "sensors": [2.0] * M}))
            page.wait_for_selector("#events li[data-kind='rejected']", timeout=WAIT)
        feed = page.text_content("#events li[data-kind='rejected']")
        shot = tmp_path / "web-console.png"
        page.screenshot(path=str(shot), full_page=True)
        print(f"\nscreenshot of the web console: {shot}")
        assert errors == []
    # Redrawn again and again while the agent streamed, never going back.
    # (a loaded machine may lag, but not by the whole stream)
    assert len([x for x in seen if x < final]) >= 3, seen
    assert seen == sorted(seen) and draws == sorted(draws)
    assert drawn["rewards"] == p.rewards.tolist()  # the chart shows the daemon's numbers
    assert drawn["uncertainties"] == p.uncertainties.tolist()
    assert drawn["labels"] == ["a0", "a1", "nothing", "average"]
    for i in np.nonzero(twin.last_sensors)[0]:  # the features the last step named
        assert f"f{i}={twin.last_sensors[i]:g}" in row
    assert shot.stat().st_size > 10_000
    assert "sensors[0]: expected a number in [0, 1], got 2.0" in feed


def test_the_banner_shows_while_the_daemon_is_down_and_no_rating_is_lost(daemon, tmp_path):
    """SIGTERM the real daemon: the banner comes; ratings made meanwhile wait in the
    console's outbox; the daemon restarts on the same port and data: the banner goes and
    every rating is applied exactly once."""
    _create(daemon)
    twin = _Twin()
    with start_console(daemon.endpoint) as console, chromium() as browser:
        page, errors = _open(browser, console)
        page.select_option("#channel", "1")
        page.locator("#channel").evaluate(
            "e => e.blur()"
        )  # keys typed into a select are not ratings
        with AgentClient("pet", connect=daemon.endpoint) as agent:
            for _ in range(4):
                seq = twin.step(agent)
            agent.flush()
        _wait_target(page, seq)
        page.keyboard.press("1")
        twin.rate(1.0, seq)
        _wait_ratings(page, "durable", 1)
        assert page.is_hidden("#banner")
        assert daemon.stop() == 0  # SIGTERM
        page.wait_for_selector("#banner", state="visible", timeout=WAIT)
        assert "unreachable" in page.text_content("#banner")
        page.keyboard.press("ArrowDown")
        page.click("#rate-plus")
        twin.rate(-1.0, seq)
        twin.rate(1.0, seq)
        _wait_ratings(page, "queued", 2)
        down = tmp_path / "web-console-down.png"
        page.screenshot(path=str(down), full_page=True)
        print(f"\nscreenshot with the daemon down: {down}")
        daemon.restart()
        page.wait_for_selector("#banner", state="hidden", timeout=WAIT)
        _wait_ratings(page, "durable", 3, timeout=WAIT)
        assert errors == []
    info = _check_model(daemon, twin)
    assert info["counters"]["feedback"] == 3


def test_a_rating_whose_answer_is_lost_is_resent_and_applied_once(daemon):
    """The console takes a rating but its answer never reaches the page: the page sends
    it again with the same id, the console sends nothing new; a page reload keeps a
    rating the console never got (localStorage) and sends it."""
    _create(daemon)
    twin = _Twin()
    with AgentClient("pet", connect=daemon.endpoint) as agent:
        seq = twin.step(agent)
        agent.flush()
    posted: list[dict] = []
    with start_console(daemon.endpoint) as console, chromium() as browser:
        page, errors = _open(browser, console)
        page.select_option("#channel", "1")
        page.locator("#channel").evaluate(
            "e => e.blur()"
        )  # keys typed into a select are not ratings
        _wait_target(page, seq)

        def lose_first_answer(route) -> None:
            posted.append(json.loads(route.request.post_data))
            if len(posted) == 1:
                route.fetch()  # the console takes it ...
                route.abort("connectionreset")  # ... and the answer is lost
            else:
                route.continue_()

        page.route("**/api/rate", lose_first_answer)
        page.keyboard.press("1")
        twin.rate(1.0, seq)
        deadline = time.monotonic() + 20
        while len(posted) < 2:  # the page sends it again (after 1 s)
            assert time.monotonic() < deadline, posted
            page.wait_for_timeout(100)
        _wait_ratings(page, "durable", 1)
        page.wait_for_function(
            "() => !JSON.parse(localStorage.getItem('fnc-web-outbox')).length", timeout=WAIT
        )  # answered: out of the outbox
        assert len({p["id"] for p in posted}) == 1
        assert page.locator("#ratings li").count() == 1
        # Now the console is out of reach for the page: the rating stays in the page ...
        page.unroute("**/api/rate")
        page.route("**/api/rate", lambda route: route.abort("connectionrefused"))
        page.keyboard.press("-")
        twin.rate(-1.0, seq)
        page.wait_for_selector("#ratings li[data-status='pending']")
        # ... and survives a reload, after which it goes out.
        page.unroute("**/api/rate")
        page.reload()
        _wait_ratings(page, "durable", 2)
        assert errors == []
    info = _check_model(daemon, twin)
    assert info["counters"]["feedback"] == 2


def _post(url: str, body: bytes, headers: dict | None = None) -> tuple[int, dict]:
    u = urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
    try:
        hdrs = {"Content-Type": "application/json"}
        hdrs.update(headers or {})
        conn.request("POST", "/api/rate", body=body, headers=hdrs)
        r = conn.getresponse()
        return r.status, json.loads(r.read() or b"{}")
    finally:
        conn.close()


def test_bad_ratings_get_a_clear_error_and_change_nothing(daemon):
    _create(daemon)
    ok = {"name": "pet", "id": "r1", "value": 1, "channel": 1, "at_seq": None}
    cases = [
        ({**ok, "value": "1"}, 400, "value: expected a finite number"),
        ({**ok, "value": True}, 400, "value: expected a finite number"),
        ({**ok, "channel": 2}, 400, "unknown channel 2"),
        ({**ok, "channel": "comfort"}, 400, "unknown channel 'comfort'"),
        ({**ok, "name": "ghost"}, 404, "ghost"),
        ({**ok, "name": "bad name"}, 400, "name"),
        ({**ok, "at_seq": -1}, 400, "at_seq"),
        ({**ok, "at_seq": 1.5}, 400, "at_seq"),
        ({**ok, "id": "x" * 65}, 400, "id:"),
        ({**ok, "colour": "red"}, 400, "unknown field(s) ['colour']"),
        ({k: v for k, v in ok.items() if k != "value"}, 400, "missing field(s) ['value']"),
        ([1, 2], 400, "expected a JSON object"),
    ]
    with start_console(daemon.endpoint) as console:
        for body, status, text in cases:
            got, answer = _post(console.url, json.dumps(body).encode())
            assert (got, text in answer.get("message", "")) == (status, True), (body, answer)
        raw = [
            (b'{"name": "pet", "id": "r2", "value": NaN, "channel": 1}', {}, 400, "NaN"),
            (b"{not json", {}, 400, "not JSON"),
            (b"x" * 5000, {}, 413, "at most 4096"),
            (json.dumps(ok).encode(), {"Content-Type": "text/plain"}, 415, "application/json"),
            (json.dumps(ok).encode(), {"Origin": "http://evil.example"}, 403, "Origin"),
            (json.dumps(ok).encode(), {"Host": "evil.example:80"}, 403, "Host header"),
        ]
        for body, headers, status, text in raw:
            got, answer = _post(console.url, body, headers)
            assert (got, text in answer.get("message", "")) == (status, True), (body, answer)
        # A huge body is cut off unread (the client may see a reset instead of the 413).
        try:
            got, answer = _post(console.url, b"x" * 10_000_000)
            assert got == 413
        except ConnectionError:
            pass
        u = urlsplit(console.url)
        idle = [socket.create_connection((u.hostname, u.port)) for _ in range(5)]
        try:  # silent clients hold a thread each, nobody else waits for them
            with socket.create_connection((u.hostname, u.port), timeout=10) as raw:
                raw.sendall(
                    f"POST /api/rate HTTP/1.1\r\nHost: {u.netloc}\r\n"
                    "Content-Type: application/json\r\n\r\n".encode()
                )
                head = b""
                while chunk := raw.recv(4096):  # the console closes it after the answer
                    head += chunk
                head = head.decode()
            assert head.startswith("HTTP/1.1 411") and "Content-Length header" in head
        finally:
            for sock in idle:
                sock.close()
        # Nothing reached the service; the console still takes a good rating after all that,
        # once however many tabs send it at the same moment.
        with AdminClient(connect=daemon.endpoint) as admin:
            assert admin.info("pet")["counters"]["feedback"] == 0
        # (on an instance the console has not opened yet: all of them pass the first look
        # for the id while the first one opens the instance's watch)
        _create(daemon, "pet2")
        answers: list[tuple[int, dict]] = []
        start = threading.Barrier(8)
        body = json.dumps({**ok, "name": "pet2"}).encode()

        def race() -> None:
            start.wait()
            answers.append(_post(console.url, body))

        racers = [threading.Thread(target=race) for _ in range(8)]
        for t in racers:
            t.start()
        for t in racers:
            t.join()
        assert sorted(a[1]["duplicate"] for a in answers) == [False] + [True] * 7, answers
        assert {a[0] for a in answers} == {200}
        deadline = time.monotonic() + 10
        while True:
            with AdminClient(connect=daemon.endpoint) as admin:
                assert admin.info("pet")["counters"]["feedback"] == 0
                counters = admin.info("pet2")["counters"]
            if counters["feedback"] or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert counters["feedback"] == 1
    assert console.proc.returncode == 0, console.stderr


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "clients.feedback_cli", *args],
        capture_output=True,
        text=True,
        env=client_env(),
        cwd=str(REPO_ROOT),
        timeout=60,
    )


def test_the_console_binds_loopback_only_unless_told_and_needs_a_service():
    wide = _cli("--web", "--host", "0.0.0.0", "--port", "0")
    assert wide.returncode == 2 and "--allow-remote" in wide.stderr
    lan = _cli("--web", "--host", "192.168.1.10", "--port", "0")
    assert lan.returncode == 2 and "not a loopback address" in lan.stderr
    mixed = _cli("--web", "pet", "1")
    assert mixed.returncode == 2 and "--web takes no VALUE" in mixed.stderr
    nobody = _cli("--web", "--port", "0", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert nobody.returncode == 3 and "cannot open a Zenoh session" in nobody.stderr


def test_the_console_serves_its_page_and_the_instances_from_liveliness(daemon):
    _create(daemon, "alpha")
    _create(daemon, "beta")
    with start_console(daemon.endpoint) as console:
        u = urlsplit(console.url)
        conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
        try:
            for path, ctype in (
                ("/", "text/html"),
                ("/static/app.js", "text/javascript"),
                ("/static/style.css", "text/css"),
            ):
                conn.request("GET", path)
                r = conn.getresponse()
                assert (r.status, r.getheader("Content-Type").split(";")[0]) == (200, ctype)
                assert len(r.read()) > 500
            conn.request("GET", "/api/instances")
            r = conn.getresponse()
            assert json.loads(r.read())["instances"] == ["alpha", "beta"]
            conn.request("GET", "/static/../console.py")
            r = conn.getresponse()
            assert r.status == 404
            r.read()
        finally:
            conn.close()


def test_a_missing_chromium_fails_the_browser_tests_naming_the_package(monkeypatch):
    import support.web

    monkeypatch.setattr(support.web.shutil, "which", lambda name: None)
    with pytest.raises(pytest.fail.Exception, match="apt-get install -y chromium"):
        with chromium():
            pass
