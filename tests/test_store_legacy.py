"""A data directory written by the previous storage format (snapshot file version 1) is
recovered by this one, in process and by the real daemon: ``fixtures/datadir-v1`` was
written by the code of commit 024960d (see ``fixtures/v1_datadir.py``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import zenoh
from fixtures import v1_datadir
from support.daemon import start_daemon
from support.wire import info, query

from fnc_service.daemon.instance import Instance
from fnc_service.model import Cartographer
from fnc_service.storage import framing
from fnc_service.storage.store import InstanceStore
from protocol import keys

FIXTURE = Path(__file__).parent / "fixtures" / "datadir-v1"


#: The model defaults of the release that wrote the fixture (they changed since, and a
#: restored model keeps the params it was created with).
FIXTURE_PARAMS = {"trace_memory": 0.7, "learning_rate": 0.01, "reward_boost": False}


def _reference() -> Cartographer:
    model = Cartographer(
        n_features=v1_datadir.M, n_actions=v1_datadir.N, n_rewards=v1_datadir.K, **FIXTURE_PARAMS
    )
    for _seq, s, r, a in v1_datadir.trace():
        if s is not None:
            model.observe(np.array(s), r)
        if a is not None:
            model.act(np.array(a))
    return model


def _copy(tmp_path: Path) -> Path:
    data = tmp_path / "data"
    shutil.copytree(FIXTURE, data)
    return data


def _same_predictions(reply: dict, model: Cartographer) -> None:
    p = model.predict()
    np.testing.assert_array_equal(np.array(reply["rewards"]), p.rewards)
    np.testing.assert_array_equal(np.array(reply["uncertainties"]), p.uncertainties)
    np.testing.assert_array_equal(np.array(reply["outcomes"]), p.outcomes)


def test_the_fixture_is_in_the_old_snapshot_format():
    snaps = sorted((FIXTURE / v1_datadir.NAME).glob("snapshot-*.fncs"))
    assert snaps and all(p.read_bytes()[4:6] == b"\x01\x00" for p in snaps)


def test_an_instance_written_by_the_previous_format_is_restored_exactly(tmp_path):
    data = _copy(tmp_path)
    store = InstanceStore(data / v1_datadir.NAME)
    inst, warnings = Instance.restore(store)
    assert warnings == []
    ref = _reference()
    assert (inst.last_seq, inst.pending) == (60, False)
    assert inst.model.to_bytes() == ref.to_bytes()
    assert inst.durability() == (60, True)
    # The next snapshot is written in the current format, and read back the same.
    record = inst.snapshot()
    assert record is not None
    new = Path(record["path"]).read_bytes()
    assert new[4:6] == framing.FILE_VERSION.to_bytes(2, "little")
    store.close()
    again, warnings = Instance.restore(InstanceStore(data / v1_datadir.NAME))
    assert warnings == [] and again.model.to_bytes() == ref.to_bytes()
    again.store.close()


def test_the_daemon_serves_a_data_directory_of_the_previous_format(tmp_path):
    data = _copy(tmp_path)
    d = start_daemon(data, service_id="legacy")
    try:
        with zenoh.open(d.client_config()) as s:
            got = info(s, v1_datadir.NAME)
            assert (got["seq"], got["pending"]) == (60, False)
            assert (got["durable_seq"], got["durable_completed"]) == (60, True)
            _same_predictions(query(s, keys.predict(v1_datadir.NAME)), _reference())
    finally:
        d.stop()
