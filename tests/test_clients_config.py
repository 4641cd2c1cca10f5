"""clients.config: the one way clients build a Zenoh config (no network needed)."""

from __future__ import annotations

import argparse
import json

import pytest
import zenoh

from clients.config import (
    DEFAULT_CONNECT,
    add_connection_args,
    client_config,
    options_from_args,
)
from protocol.errors import InvalidError


def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_default_config_is_a_client_of_localhost_without_multicast():
    conf = client_config(env={})
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == [DEFAULT_CONNECT]
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "connect/retry")["period_max_ms"] == 500
    # A stalled daemon must not make a BLOCK publisher close its link after 5 s.
    assert _get(conf, "transport/link/tx/queue/congestion_control/block/wait_before_close") == (
        30_000_000
    )


def test_connect_accepts_a_list_or_comma_separated_endpoints():
    conf = client_config(connect=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2,tcp/127.0.0.1:3"], env={})
    assert _get(conf, "connect/endpoints") == [
        "tcp/127.0.0.1:1",
        "tcp/127.0.0.1:2",
        "tcp/127.0.0.1:3",
    ]


def test_fnc_connect_environment_variable_is_used_when_no_connect_is_given():
    env = {"FNC_CONNECT": "tcp/127.0.0.1:9001"}
    assert _get(client_config(env=env), "connect/endpoints") == ["tcp/127.0.0.1:9001"]
    explicit = client_config(connect="tcp/127.0.0.1:9002", env=env)
    assert _get(explicit, "connect/endpoints") == ["tcp/127.0.0.1:9002"]


def test_a_zenoh_config_file_keeps_what_it_sets(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text(
        "{ mode: 'peer', connect: { endpoints: ['tcp/127.0.0.1:9100'] },\n"
        "  transport: { link: { tx: { queue: { congestion_control: { block: {\n"
        "    wait_before_close: 1000 } } } } } } }\n"
    )
    conf = client_config(zenoh_config=path, env={})
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9100"]
    assert _get(conf, "transport/link/tx/queue/congestion_control/block/wait_before_close") == 1000
    assert _get(conf, "scouting/multicast/enabled") is False  # left unset by the file
    # --connect still wins over the file's endpoints.
    over = client_config(zenoh_config=path, connect="tcp/127.0.0.1:9200", env={})
    assert _get(over, "connect/endpoints") == ["tcp/127.0.0.1:9200"]


def test_zenoh_config_environment_variable_names_the_file(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text("{ connect: { endpoints: ['tcp/127.0.0.1:9300'] } }")
    conf = client_config(env={"ZENOH_CONFIG": str(path)})
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9300"]
    assert _get(conf, "mode") == "client"


def test_a_missing_config_file_is_a_clear_error(tmp_path):
    missing = tmp_path / "nope.json5"
    with pytest.raises(InvalidError, match="nope.json5"):
        client_config(zenoh_config=missing, env={})


def test_a_broken_config_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.json5"
    path.write_text("{ mode: 'client', ")
    with pytest.raises(InvalidError, match="bad.json5"):
        client_config(zenoh_config=path, env={})


def test_a_malformed_endpoint_is_rejected_naming_it():
    with pytest.raises(InvalidError, match="bogus"):
        client_config(connect="bogus", env={})
    with pytest.raises(InvalidError, match="connect"):
        client_config(connect=[7447], env={})  # type: ignore[list-item]


def test_every_cli_gets_the_same_connection_flags():
    parser = add_connection_args(argparse.ArgumentParser())
    args = parser.parse_args(
        ["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--prefix", "lab/fnc"]
    )
    opts = options_from_args(args)
    assert opts.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert opts.prefix == "lab/fnc"
    assert opts.kwargs() == {
        "connect": ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"],
        "zenoh_config": None,
        "prefix": "lab/fnc",
    }
    assert _get(opts.zenoh, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    defaults = options_from_args(parser.parse_args([]))
    assert defaults.connect is None and defaults.prefix == "fnc"


def test_a_wildcard_prefix_is_refused():
    parser = add_connection_args(argparse.ArgumentParser())
    with pytest.raises(InvalidError, match="prefix"):
        options_from_args(parser.parse_args(["--prefix", "fnc/*"]))


def test_one_connection_object_is_checked_once_and_shared():
    from clients.config import ConnectionOptions

    opts = ConnectionOptions(connect="tcp/127.0.0.1:1", timeout=2)
    assert opts.wait(None) == 2.0 and opts.wait(0.5) == 0.5
    assert opts.zenoh is opts.zenoh  # built once: every session of a client shares it
    for bad in (0, -1, float("nan"), float("inf"), "5", True):
        with pytest.raises(ValueError, match="timeout"):
            ConnectionOptions(timeout=bad)
        with pytest.raises(ValueError, match="timeout"):
            opts.wait(bad)
    with pytest.raises(InvalidError, match="prefix"):
        ConnectionOptions(prefix="fnc/*")
    for bad in (123, b"tcp/127.0.0.1:1", [1], ["tcp/127.0.0.1:1", None]):
        with pytest.raises(InvalidError, match="connect"):
            ConnectionOptions(connect=bad)
    with pytest.raises(InvalidError, match="config"):
        ConnectionOptions(config={"mode": "client"})
    merged = ConnectionOptions.of(opts, {"prefix": "lab/fnc"})
    assert (merged.prefix, merged.timeout, merged.connect) == ("lab/fnc", 2.0, opts.connect)
    with pytest.raises(TypeError, match="connetc"):
        ConnectionOptions.of(None, {"connetc": "tcp/127.0.0.1:1"})
    with pytest.raises(TypeError, match="ConnectionOptions"):
        ConnectionOptions.of({"connect": "x"}, {})  # type: ignore[arg-type]
