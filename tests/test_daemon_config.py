"""The service configuration: TOML validation, flag layering, Zenoh config building.

Pure tests (no daemon): the subprocess tests of the same rules are in
``test_daemon_lifecycle.py``.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import pytest

from fnc_service.daemon.config import Config, ConfigError, InstanceSpec, load_config
from fnc_service.daemon.zenoh_config import front_config, listen_endpoints, mode_of

ROOT = Path(__file__).resolve().parents[1]


def test_no_file_gives_the_embedded_default():
    cfg = load_config(None)
    assert cfg.service.id == "default" and cfg.service.prefix == "fnc"
    assert cfg.service.data_dir == Path("./var")
    conf = front_config(cfg.zenoh)
    assert mode_of(conf) == "router"
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_flags_override_the_file_and_the_file_overrides_the_zenoh_file(tmp_path):
    zfile = tmp_path / "z.json5"
    zfile.write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9001"] },'
        " scouting: { multicast: { enabled: false } } }"
    )
    toml = tmp_path / "s.toml"
    toml.write_text(
        '[service]\nid = "fromfile"\ndata_dir = "d"\n'
        '[zenoh]\nconfig_file = "z.json5"\nconnect = ["tcp/127.0.0.1:9100"]\n'
    )
    cfg = load_config(toml)
    assert cfg.service.data_dir == tmp_path / "d"  # relative to the file
    assert cfg.zenoh.config_file == zfile
    conf = front_config(cfg.zenoh)
    assert mode_of(conf) == "peer"
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:9001"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9100"]
    over = cfg.with_overrides(service_id="flag", listen=["tcp/127.0.0.1:9002"], mode="router")
    assert over.service.id == "flag"
    conf = front_config(over.zenoh)
    assert mode_of(conf) == "router"
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:9002"]


@pytest.mark.parametrize(
    "text, words",
    [
        ("[service]\nid = ''\n", "service.id"),
        ("[service]\nprefix = 'a/*'\n", "service.prefix"),
        ("[service]\nunknown = 1\n", "service.unknown"),
        ("[journal]\nfsync = 'sometimes'\n", "journal.fsync"),
        ("[snapshot]\nevery_steps = -1\n", "snapshot.every_steps"),
        (
            "[[instances]]\nname='a'\nn_features=2\nn_actions=1\n"
            "[[instances]]\nname='a'\nn_features=2\nn_actions=1\n",
            "declared twice",
        ),
        (
            "[[instances]]\nname='a'\nn_features=2\nn_actions=1\nn_rewards=2\nreward_names=['x']\n",
            "reward_names",
        ),
    ],
)
def test_bad_files_are_refused_naming_the_key(tmp_path, text, words):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=words.replace("*", r"\*")):
        load_config(p)


def test_missing_file_and_bad_zenoh_file_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")
    z = tmp_path / "z.json5"
    z.write_text("{ mode: ")
    cfg = Config().with_overrides(zenoh_config=z)
    with pytest.raises(ConfigError, match="zenoh config file"):
        front_config(cfg.zenoh)


def test_the_deploy_examples_are_valid():
    cfg = load_config(ROOT / "deploy" / "fnc-service.toml")
    assert cfg.zenoh.config_file == ROOT / "deploy" / "zenoh-router.json5"
    conf = front_config(cfg.zenoh)
    assert mode_of(conf) == "router"
    assert listen_endpoints(conf) == ["tcp/127.0.0.1:7447"]
    assert [i.name for i in cfg.instances] == ["bandit"]


def test_instance_spec_channel_names():
    assert InstanceSpec(name="a", n_features=1, n_actions=1, n_rewards=2).channel_names() == [
        "0",
        "1",
    ]
    spec = InstanceSpec(name="a", n_features=1, n_actions=1, n_rewards=2, reward_names=["x", "y"])
    assert spec.channel_names() == ["x", "y"]


SERVICE_NAMES = {
    "fnc_service.daemon.config": {
        "ConfigError",
        "SessionOpenError",
        "ServiceSection",
        "ZenohSection",
        "SnapshotSection",
        "JournalSection",
        "LimitsSection",
        "InstanceSpec",
        "Config",
        "DEFAULT_LISTEN",
        "MAX_WORKERS",
        "PRESETS",
        "load_config",
        "MetricsSection",
        "metrics_address",
    },
    "fnc_service.daemon.metrics": {
        "Metrics",
        "LatencyHistogram",
        "PREDICT_BUCKETS",
        "FSYNC_BUCKETS",
    },
    "fnc_service.daemon.service": {"Service", "ENCODING"},
    "fnc_service.daemon.workers": {
        "WORKERS_DIR",
        "Supervisor",
        "worker_dir",
        "worker_id",
        "check_single_process_dir",
        "run_worker",
    },
    "fnc_service.daemon.registry": {"Registry", "FDS_PER_INSTANCE", "FD_RESERVE", "NAME_WAIT_S"},
    "fnc_service.storage.datadir": {"LOCK_NAME", "DataDirError", "DataDirLocked", "DataDirLock"},
    "fnc_service.daemon.instance": {"Instance", "build_model", "META_VERSION", "WAITING"},
    "fnc_service.daemon.feedback": {
        "Feedback",
        "WAITING",
        "MAX_FEEDBACK_WRITERS",
        "MAX_WAITING_REWARDS",
        "MAX_WAITING_PER_WRITER",
    },
    "fnc_service.daemon.cli": {
        "main",
        "build_parser",
        "serve_config",
        "raise_open_file_limit",
        "log_kernel_path",
        "STOP_SIGNALS",
        "EXIT_OK",
        "EXIT_TRANSIENT",
        "EXIT_CONFIG",
        "EXIT_DATA_DIR",
        "EXIT_LOCKED",
    },
}


@pytest.mark.parametrize("module", sorted(SERVICE_NAMES))
def test_service_public_names_are_pinned(module):
    mod = importlib.import_module(module)
    assert set(mod.__all__) == SERVICE_NAMES[module]
    for name in mod.__all__:
        assert hasattr(mod, name)


def test_errors_module_is_the_protocol_tree():
    import fnc_service.errors as fe
    import protocol.errors as pe

    assert fe.NotFoundError is pe.NotFoundError
    assert set(fe.__all__) == set(pe.__all__)


def _rule(conf, rule_id: str) -> dict | None:
    rules = json.loads(conf.get_json("qos/network")) or []
    return next((r for r in rules if r.get("id") == rule_id), None)


def test_forwarded_puts_are_droppable_on_every_link_to_another_process(tmp_path):
    """Embedded default and a user's Zenoh file alike: puts on the service prefix that
    the router sends over a link to another process (unix sockets too) go DROP; a user's
    rule of the same id is kept as written."""
    cfg = load_config(None).with_overrides(service_id="t")
    for section in (cfg.zenoh, load_config(ROOT / "deploy" / "fnc-service.toml").zenoh):
        conf = front_config(section, prefix="lab")
        rule = _rule(conf, "fnc-forward-drop")
        assert rule is not None
        assert rule["key_exprs"] == ["lab/**"] and rule["flows"] == ["egress"]
        assert set(rule["messages"]) == {"put", "delete"}
        assert rule["overwrite"]["congestion_control"] == "drop"
        assert "tcp" in rule["link_protocols"] and "tls" in rule["link_protocols"]
        assert "unixsock-stream" in rule["link_protocols"]
        assert _rule(conf, "fnc-replies-drop") is not None
    zfile = tmp_path / "z.json5"
    zfile.write_text(
        '{ mode: "router", qos: { network: [ { id: "fnc-forward-drop",'
        ' messages: ["put"], flows: ["egress"], key_exprs: ["other/**"],'
        ' overwrite: { congestion_control: "drop" } } ] } }'
    )
    toml = tmp_path / "s.toml"
    toml.write_text('[zenoh]\nconfig_file = "z.json5"\n')
    conf = front_config(load_config(toml).zenoh)
    assert _rule(conf, "fnc-forward-drop")["key_exprs"] == ["other/**"]


def test_the_three_host_fabric_example_connects_every_host_to_the_others():
    files = sorted((ROOT / "deploy" / "fabric").glob("host-*.toml"))
    assert len(files) == 3
    cfgs = [load_config(f) for f in files]
    assert len({c.service.id for c in cfgs}) == 3
    listens = {c.service.id: set(c.zenoh.listen or []) for c in cfgs}
    for c in cfgs:
        others = set().union(*(v for k, v in listens.items() if k != c.service.id))
        assert set(c.zenoh.connect or []) == others, c.service.id
