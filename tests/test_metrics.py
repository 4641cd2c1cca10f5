"""The Prometheus endpoint of a real daemon, scraped over HTTP and parsed with
``prometheus_client``'s own parser: its numbers are the instance's ``info`` numbers."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from support.daemon import REPO_ROOT, client_env, free_port, start_daemon
from support.wire import info, step_publisher, wait_until

from clients import AdminClient, AgentClient, FeedbackClient, PlannerClient
from fnc_service.daemon.cli import EXIT_CONFIG, EXIT_TRANSIENT
from fnc_service.daemon.config import ConfigError, load_config, metrics_address
from protocol import codec


def scrape(port: int) -> dict[tuple[str, tuple], float]:
    """``{(sample name, sorted labels): value}`` of one scrape of ``/metrics``."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
        assert resp.status == 200
        text = resp.read().decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def of(samples: dict, name: str, **labels: str) -> float:
    return samples[(name, tuple(sorted(labels.items())))]


def instance_samples(samples: dict, name: str) -> dict:
    return {k: v for k, v in samples.items() if ("instance", name) in k[1]}


@pytest.fixture
def metered(tmp_path):
    port = free_port()
    d = start_daemon(tmp_path / "data", extra_args=["--metrics", f"127.0.0.1:{port}"])
    try:
        yield d, port
    finally:
        if d.running:
            d.stop()


def test_a_scrape_gives_the_numbers_of_info(metered):
    d, port = metered
    c = {"connect": d.endpoint}
    with AdminClient(**c) as admin:
        admin.create(
            "robot", n_features=3, n_actions=2, n_rewards=2, reward_names=["task", "human"]
        )
    rng = np.random.default_rng(3)
    with (
        AgentClient("robot", **c) as agent,
        FeedbackClient("robot", **c) as fb,
        PlannerClient("robot", **c) as planner,
    ):
        for t in range(40):
            agent.step(rng.random(3), [float(t % 3), 0.5], [t % 2, 1], end=(t % 10 == 9))
        agent.flush()
        for v in (1.0, -1.0, 0.5):
            fb.send(v, "human")
        fb.confirm()
        for _ in range(5):
            planner.predict()
        planner.predict(rng.random(3))
        # A predict parked for a step not seen yet, and a reward waiting for its step.
        last = agent.last_seq
        parked: list = []
        waiter = threading.Thread(
            target=lambda: parked.append(planner.predict(min_seq=last + 1, timeout=10))
        )
        waiter.start()
        fb.send(2.0, "task", at_seq=last + 1)
        wait_until(
            lambda: (
                of(scrape(port), "fnc_waiting_predicts", instance="robot") == 1
                and of(scrape(port), "fnc_waiting_rewards", instance="robot") == 1
            ),
            what="a parked predict and a waiting reward in the scrape",
        )
        agent.step(rng.random(3), [0.0, 0.0], [1, 0])
        waiter.join(10)
        assert parked and parked[0].seq == last + 1
        fb.confirm()
        agent.flush()
    # A duplicate (a resend of seq 0) and an invalid step (4 sensors for M=3), raw.
    import zenoh

    with zenoh.open(d.client_config()) as z:
        pub = step_publisher(z, "robot")
        pub.put(codec.encode({"seq": 0, "sensors": [0.0, 0.0, 0.0]}))
        pub.put(codec.encode({"seq": 10**6, "sensors": [0.0, 0.0, 0.0, 0.0]}))
        wait_until(
            lambda: (
                info(z, "robot")["counters"]["rejected"] == 1
                and info(z, "robot")["counters"]["duplicates"] == 1
            ),
            what="both counted",
        )
        got = info(z, "robot")
        s = scrape(port)

    counters = got["counters"]
    assert counters["steps"] == 41 and counters["episodes"] == 4 and counters["feedback"] == 4
    for key in (
        "steps",
        "actions",
        "auto_completed",
        "episodes",
        "duplicates",
        "rejected",
        "feedback",
        "feedback_duplicates",
    ):
        assert of(s, f"fnc_{key}_total", instance="robot") == counters[key], key
    assert of(s, "fnc_seq", instance="robot") == got["seq"]
    assert of(s, "fnc_durable_seq", instance="robot") == got["durable_seq"]
    assert of(s, "fnc_model_bytes", instance="robot") == got["model_bytes"]
    assert of(s, "fnc_history_bytes", instance="robot") == got["history_bytes"]
    assert of(s, "fnc_rejections_total", instance="robot", code="invalid") == 1
    assert of(s, "fnc_waiting_predicts", instance="robot") == 0
    assert of(s, "fnc_waiting_rewards", instance="robot") == 0
    assert of(s, "fnc_storage_error", instance="robot") == 0
    # 6 predicts answered at once; the parked one waited for a step and is not counted.
    assert of(s, "fnc_predict_seconds_count", instance="robot") == 6
    assert of(s, "fnc_predict_seconds_bucket", instance="robot", le="+Inf") == 6
    assert 0 < of(s, "fnc_predict_seconds_sum", instance="robot") < 6 * 5.0
    assert of(s, "fnc_instances", state="ready") == 1
    assert of(s, "fnc_instances", state="failed") == 0
    assert of(s, "fnc_sessions", mode="client") >= 1  # the raw session was still open
    assert of(s, "fnc_events_published_total") >= 1  # at least the rejection's event
    assert of(s, "fnc_storage_errors_total") == 0
    # The interval flusher fsynced the journal at least once.
    assert of(s, "fnc_journal_fsync_seconds_count") >= 1
    assert of(s, "fnc_journal_fsync_seconds_bucket", le="+Inf") == of(
        s, "fnc_journal_fsync_seconds_count"
    )
    assert (
        of(
            s,
            "fnc_service",
            service="test",
            prefix="fnc",
            protocol=got["protocol"],
            version=_version(),
        )
        == 1
    )


def _version() -> str:
    from fnc_service import __version__

    return __version__


def test_a_deleted_instance_disappears_from_the_scrape(metered):
    d, port = metered
    with AdminClient(connect=d.endpoint) as admin:
        for name in ("a", "b"):
            admin.create(name, n_features=2, n_actions=1)
        with PlannerClient("a", connect=d.endpoint) as planner:
            planner.predict()
        assert instance_samples(scrape(port), "a")
        admin.delete("a")
        s = scrape(port)
        assert instance_samples(s, "a") == {}
        assert of(s, "fnc_steps_total", instance="b") == 0
        assert of(s, "fnc_instances", state="ready") == 1
        # Created again under the same name: it starts afresh (no old predict latencies).
        admin.create("a", n_features=2, n_actions=1)
        s = scrape(port)
        assert of(s, "fnc_steps_total", instance="a") == 0
        assert ("fnc_predict_seconds_count", (("instance", "a"),)) not in s


def test_metrics_are_off_unless_configured(tmp_path):
    port = free_port()
    d = start_daemon(tmp_path / "data")
    try:
        assert "metrics on" not in d.log()
        with pytest.raises(urllib.error.URLError):
            urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2)
    finally:
        d.stop()


def _serve(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "fnc_service",
            "serve",
            "--data-dir",
            str(tmp_path / "data"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=client_env(),
        cwd=REPO_ROOT,
    )


@pytest.mark.parametrize(
    "listen",
    [
        "9464",
        "127.0.0.1",
        ":9464",
        "127.0.0.1:0",
        "127.0.0.1:65536",
        "metrics.example:80",
        "[127.0.0.1]:80",
        "::1:9464",
        "127.0.0.1:94x",
    ],
)
def test_a_bad_metrics_address_in_the_config_is_refused_at_start(tmp_path, listen):
    conf = tmp_path / "fnc.toml"
    conf.write_text(f'[metrics]\nlisten = "{listen}"\n')
    proc = _serve(tmp_path, "--config", str(conf))
    assert proc.returncode == EXIT_CONFIG, proc.stderr
    assert "metrics.listen" in proc.stderr and "configuration error" in proc.stderr
    assert "fnc-service ready" not in proc.stderr


def test_bad_metrics_flags_and_keys_are_refused_with_the_config_exit_code(tmp_path):
    proc = _serve(tmp_path, "--metrics", "localhost")
    assert proc.returncode == EXIT_CONFIG and "metrics.listen" in proc.stderr, proc.stderr
    conf = tmp_path / "fnc.toml"
    conf.write_text("[metrics]\nport = 9464\n")
    proc = _serve(tmp_path, "--config", str(conf))
    assert proc.returncode == EXIT_CONFIG and "metrics.port" in proc.stderr, proc.stderr
    conf.write_text("[metrics]\nlisten = 9464\n")
    proc = _serve(tmp_path, "--config", str(conf))
    assert proc.returncode == EXIT_CONFIG and "metrics.listen" in proc.stderr, proc.stderr


def test_a_metrics_port_in_use_stops_the_start_as_transient(tmp_path):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        proc = _serve(tmp_path, "--metrics", f"127.0.0.1:{port}")
    assert proc.returncode == EXIT_TRANSIENT, proc.stderr
    assert f"cannot serve metrics on 127.0.0.1:{port}" in proc.stderr
    assert "fnc-service ready" not in proc.stderr


def test_metrics_addresses_are_parsed_strictly():
    assert metrics_address("127.0.0.1:9464") == ("127.0.0.1", 9464)
    assert metrics_address("[::1]:9464") == ("::1", 9464)
    assert metrics_address("localhost:1") == ("localhost", 1)
    assert metrics_address("0.0.0.0:65535") == ("0.0.0.0", 65535)
    for bad in ("", ":1", "127.0.0.1:", "1.2.3:80", "[::1]", "localhost:-1", " 127.0.0.1:80"):
        with pytest.raises(ValueError):
            metrics_address(bad)


def test_the_metrics_section_of_a_config_file(tmp_path):
    conf = tmp_path / "fnc.toml"
    conf.write_text('[metrics]\nlisten = "[::1]:9464"\n')
    assert load_config(conf).metrics.listen == "[::1]:9464"
    assert load_config(None).metrics.listen is None
    conf.write_text('[metrics]\nlisten = "*:9464"\n')
    with pytest.raises(ConfigError, match="metrics.listen"):
        load_config(conf)
