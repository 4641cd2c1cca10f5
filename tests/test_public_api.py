"""Pins the public names of the model and of the wire-protocol package.

A change here is an API change: update this test *and* the CHANGELOG together.
(Only ``fnc_service.model`` and ``protocol`` are pinned here; the service and the
clients pin their own names.)
"""

from __future__ import annotations

import importlib
import inspect

import pytest

PROTOCOL_NAMES = {
    "protocol": {
        "PROTOCOL_VERSION",
        "PROTOCOL_MINOR",
        "PROTOCOL_REVISION",
        "ProtocolVersionError",
        "codec",
        "errors",
        "keys",
        "messages",
        "replies",
        "version",
        "FncError",
        "InvalidError",
        "DimensionError",
        "ValueRangeError",
        "FieldTypeError",
        "SnapshotError",
        "TooLargeError",
        "NotFoundError",
        "ExistsError",
        "NotReadyError",
        "StorageError",
        "GapError",
        "ConflictError",
        "UnreachableError",
        "DeliveryError",
        "UnavailableError",
        "RemoteError",
        "error_to_wire",
        "error_from_wire",
    },
    "protocol.errors": {
        "FncError",
        "InvalidError",
        "DimensionError",
        "ValueRangeError",
        "FieldTypeError",
        "SnapshotError",
        "TooLargeError",
        "NotFoundError",
        "ExistsError",
        "NotReadyError",
        "StorageError",
        "GapError",
        "ConflictError",
        "UnreachableError",
        "DeliveryError",
        "UnavailableError",
        "RemoteError",
        "error_to_wire",
        "error_from_wire",
    },
    "protocol.version": {
        "PROTOCOL_VERSION",
        "PROTOCOL_MINOR",
        "PROTOCOL_REVISION",
        "ProtocolVersionError",
        "parse_revision",
        "check_revision",
    },
    "protocol.codec": {
        "DEFAULT_MAX_PAYLOAD",
        "encode",
        "decode",
        "decode_map",
        "map_items_raw",
        "entries_raw",
        "map_is_unique",
        "batch_payload",
    },
    "protocol.keys": {
        "DEFAULT_PREFIX",
        "NAME_PATTERN",
        "INSTANCE_TOPICS",
        "ADMIN_OPS",
        "validate_name",
        "validate_prefix",
        "step",
        "reward",
        "predict",
        "info",
        "events",
        "admin",
        "admin_any",
        "live_service",
        "live_instance",
        "live_host",
        "live_hosts",
        "live_all",
        "live_services",
        "claim",
        "claims",
        "service_events",
        "instance_wildcard",
        "parse_instance_key",
    },
    "protocol.messages": {
        "Step",
        "CheckedStep",
        "Reward",
        "WRITER_PATTERN",
        "parse_stream",
        "parse_info",
        "PredictRequest",
        "Event",
        "parse_step",
        "parse_batch",
        "BATCH_FIELD",
        "DEFAULT_MAX_BATCH_STEPS",
        "parse_reward",
        "parse_predict",
        "parse_event",
        "check_step",
        "check_predict",
        "step_to_wire",
        "reward_to_wire",
        "predict_to_wire",
        "prediction_to_wire",
        "event_to_wire",
    },
    "protocol.replies": {
        "Prediction",
        "parse_prediction",
        "protocol_from_reply",
        "Durability",
        "dims_from_info",
        "last_seq_from_info",
        "durability_from_info",
        "durability_from_event",
        "feedback_count_from_info",
        "refused_step_seq",
        "storage_refusal",
        "storage_recovered",
        "step_gap",
        "stream_writer",
        "conflict_for",
        "feedback_stream_from_info",
    },
    "protocol.validate": {
        "unit_vector",
        "binary_vector",
        "reward_vector",
        "reward_value",
        "REWARD_MAX",
        "finite_number",
        "whole_number",
        "SEQ_MAX",
        "seq_number",
    },
}

MODEL_NAMES = {"Cartographer", "Prediction", "DEFAULT_TRACE_FLOOR", "SNAPSHOT_VERSION"}
CARTOGRAPHER_MEMBERS = {
    "observe",
    "predict",
    "act",
    "feedback",
    "to_bytes",
    "from_bytes",
    "like_naive_cartographer",
    "n_features",
    "n_actions",
    "n_rewards",
    "params",
    "steps",
    "nbytes",
    "trace",
    "feedback_trace",
    "feature_trace_ref",
    "naive_cartographer_options",
    "end_episode",
    "state",
    "from_state",
    "predict_valid",
}


@pytest.mark.parametrize("module", sorted(PROTOCOL_NAMES))
def test_protocol_public_names_are_pinned(module):
    mod = importlib.import_module(module)
    assert set(mod.__all__) == PROTOCOL_NAMES[module]
    assert len(mod.__all__) == len(set(mod.__all__)), "duplicate names in __all__"
    for name in mod.__all__:
        assert hasattr(mod, name), f"{module}.__all__ names {name!r}, which does not exist"


def test_model_public_names_are_pinned():
    mod = importlib.import_module("fnc_service.model")
    assert set(mod.__all__) == MODEL_NAMES
    for name in mod.__all__:
        assert hasattr(mod, name)


def test_cartographer_has_the_documented_members():
    from fnc_service.model import Cartographer

    model = Cartographer(n_features=2, n_actions=1, n_rewards=1)
    missing = {n for n in CARTOGRAPHER_MEMBERS if not hasattr(model, n)}
    assert not missing, f"Cartographer lacks {sorted(missing)}"


def test_cartographer_options_are_keyword_only_with_the_documented_defaults():
    from fnc_service.model import Cartographer

    params = inspect.signature(Cartographer).parameters
    for name in ("n_features", "n_actions", "n_rewards"):
        assert name in params
    documented = {
        "feature_memory": 0.0,
        "trace_memory": 0.0,
        "learning_rate": 0.03,
        "reward_boost": True,
    }
    for name, default in documented.items():
        assert params[name].kind is inspect.Parameter.KEYWORD_ONLY, name
        assert params[name].default == default, name
    assert params["trace_floor"].kind is inspect.Parameter.KEYWORD_ONLY


def test_naive_preset_has_the_libraries_signature():
    from fnc_service.model import Cartographer

    params = inspect.signature(Cartographer.like_naive_cartographer).parameters
    assert list(params)[:2] == ["n_sensors", "n_actions"]
    assert {
        k: params[k].default
        for k in ("n_rewards", "feature_decay_rate", "trace_decay_rate", "reward_update_rate")
    } == {
        "n_rewards": 1,
        "feature_decay_rate": 1.0,
        "trace_decay_rate": 0.3,
        "reward_update_rate": 0.01,
    }


def test_prediction_carries_the_three_arrays():
    from fnc_service.model import Cartographer, Prediction

    p = Cartographer(n_features=2, n_actions=1, n_rewards=1).predict()
    assert isinstance(p, Prediction)
    assert {"outcomes", "rewards", "uncertainties"} <= set(dir(p))


def test_one_prediction_class_for_the_model_the_wire_and_the_clients():
    import clients
    from fnc_service.model import Cartographer, Prediction
    from protocol import messages, replies

    assert Prediction is replies.Prediction is clients.Prediction
    p = Cartographer(n_features=3, n_actions=2, n_rewards=1).predict([1.0, 0.0, 0.5])
    back = replies.parse_prediction(
        messages.prediction_to_wire(7, p.rewards, p.uncertainties, p.outcomes)
    )
    assert back.seq == 7 and (back.n_actions, back.do_nothing, back.average) == (2, 2, 3)
    for field in ("rewards", "uncertainties", "outcomes"):
        assert getattr(back, field).tobytes() == getattr(p, field).tobytes()


@pytest.mark.parametrize(
    "reply, what",
    [
        ([], "expected a map"),
        ({"rewards": [0.0, 0.0, 0.0]}, "uncertainties"),
        ({"rewards": [0.0, 0.0], "uncertainties": [0.0, 0.0, 0.0]}, "N\\+2"),
        ({"rewards": ["x", 0, 0], "uncertainties": [0.0, 0.0, 0.0]}, "not numeric"),
        ({"rewards": [0.0] * 3, "uncertainties": [0.0] * 3, "outcomes": [[0.0]]}, "rows"),
        ({"rewards": [0.0] * 3, "uncertainties": [0.0] * 3, "seq": True}, "seq"),
    ],
)
def test_a_malformed_predict_reply_is_refused_naming_the_field(reply, what):
    from protocol import replies
    from protocol.errors import RemoteError

    with pytest.raises(RemoteError, match=what):
        replies.parse_prediction(reply)
