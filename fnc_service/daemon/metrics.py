"""Prometheus metrics of a running service, on an opt-in HTTP endpoint.

Off by default; ``[metrics] listen = "127.0.0.1:9464"`` (or ``fnc-service serve
--metrics 127.0.0.1:9464``) serves ``http://127.0.0.1:9464/metrics`` with
``prometheus_client``'s own HTTP server, bound to exactly that address. Every metric is
listed in the README ("Metrics").

The hot path pays (almost) nothing: counters the instances already keep (the ``info``
counters, sizes, waiting rewards) are read when Prometheus scrapes, by a custom
collector, so a step increments nothing new. Only latencies are measured as they
happen: predict replies (:meth:`Metrics.observe_predict`, a lock and a bisect) and journal
fsyncs (:func:`fnc_service.storage.journal.set_fsync_observer`). Deleted instances
disappear from the next scrape (the collector walks the instances served now, and a
histogram belongs to its instance object, not to its name)::

    m = Metrics(service); m.start()     # binds [metrics] listen or raises SessionOpenError
    m.observe_predict(inst, seconds)
    m.stop()
"""

from __future__ import annotations

import bisect
import logging
import threading
import weakref
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from prometheus_client.core import (
    CollectorRegistry,
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)
from prometheus_client.exposition import start_http_server

from fnc_service import __version__
from fnc_service.daemon.config import SessionOpenError, metrics_address
from fnc_service.storage import journal
from protocol.version import PROTOCOL_REVISION

if TYPE_CHECKING:
    from fnc_service.daemon.instance import Instance
    from fnc_service.daemon.service import Service

__all__ = ["Metrics", "LatencyHistogram", "PREDICT_BUCKETS", "FSYNC_BUCKETS"]

log = logging.getLogger("fnc_service.daemon.metrics")

#: Upper bounds (seconds) of the predict latency buckets: a loopback predict takes a few
#: hundred microseconds (README, "Speed"), a loaded one milliseconds.
PREDICT_BUCKETS = (
    0.0001,
    0.00025,
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
)
#: ... of journal fsyncs: tens of microseconds on tmpfs, milliseconds to seconds on disks.
FSYNC_BUCKETS = (*PREDICT_BUCKETS, 5.0)

#: The info counters exported per instance: counter key -> (metric name, help).
_COUNTER_METRICS = {
    "steps": ("fnc_steps", "observations applied (info counters.steps)"),
    "actions": ("fnc_actions", "completions applied (info counters.actions)"),
    "auto_completed": (
        "fnc_auto_completed",
        "steps completed with no action because the "
        "next observation came first (info counters.auto_completed)",
    ),
    "episodes": (
        "fnc_episodes",
        "episodes ended by a step with end: true (info counters.episodes)",
    ),
    "duplicates": ("fnc_duplicates", "resent steps ignored (info counters.duplicates)"),
    "rejected": (
        "fnc_rejected",
        "steps and rewards refused, every code together (info counters.rejected)",
    ),
    "feedback": ("fnc_feedback", "rewards applied (info counters.feedback)"),
    "feedback_duplicates": (
        "fnc_feedback_duplicates",
        "resent rewards ignored (info counters.feedback_duplicates)",
    ),
}


class LatencyHistogram:
    """Cumulative-bucket histogram of durations in seconds; thread-safe, cheap to feed."""

    def __init__(self, buckets: Sequence[float]) -> None:
        self.bounds = tuple(float(b) for b in buckets)
        self._counts = [0] * (len(self.bounds) + 1)  # the last one: above every bound
        self._sum = 0.0
        self._lock = threading.Lock()

    def observe(self, seconds: float) -> None:
        i = bisect.bisect_left(self.bounds, seconds)  # a bound is inclusive ("le")
        with self._lock:
            self._counts[i] += 1
            self._sum += seconds

    def read(self) -> tuple[list[tuple[str, int]], float]:
        """``([(le, cumulative count), ..., ("+Inf", total)], sum)``."""
        with self._lock:
            counts, total = list(self._counts), self._sum
        out, running = [], 0
        for bound, n in zip((*(repr(b) for b in self.bounds), "+Inf"), counts, strict=True):
            running += n
            out.append((bound, running))
        return out, total


class Metrics:
    """The collector and HTTP endpoint of one :class:`Service`."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.address = (
            metrics_address(service.config.metrics.listen)
            if service.config.metrics.listen is not None
            else None
        )
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_Collector(self))
        self.fsync = LatencyHistogram(FSYNC_BUCKETS)
        # Per instance object: a name deleted and created again starts afresh.
        self._predict: weakref.WeakKeyDictionary[Instance, LatencyHistogram] = (
            weakref.WeakKeyDictionary()
        )
        self._predict_lock = threading.Lock()
        self._server: Any = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Bind the endpoint (if configured) and start timing journal fsyncs."""
        if self.address is None:
            return
        host, port = self.address
        try:
            self._server, self._thread = start_http_server(port, host, registry=self.registry)
        except OSError as exc:  # in use (perhaps by a daemon still exiting), not assignable
            raise SessionOpenError(
                f"cannot serve metrics on {host}:{port}: {exc.strerror or exc}"
            ) from exc
        journal.set_fsync_observer(self.fsync.observe)
        log.info("metrics on http://%s/metrics", self.url_host())

    def url_host(self) -> str:
        assert self.address is not None
        host, port = self.address
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def stop(self) -> None:
        if self._server is None:
            return
        journal.set_fsync_observer(None, only=self.fsync.observe)
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._server = self._thread = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    # ------------------------------------------------------------------ hot path
    def observe_predict(self, inst: Instance, seconds: float) -> None:
        hist = self._predict.get(inst)
        if hist is None:
            with self._predict_lock:
                hist = self._predict.get(inst)
                if hist is None:
                    hist = self._predict[inst] = LatencyHistogram(PREDICT_BUCKETS)
        hist.observe(seconds)

    def predict_histogram(self, inst: Instance) -> LatencyHistogram | None:
        return self._predict.get(inst)


class _Collector:
    """Reads everything at scrape time (``prometheus_client`` calls :meth:`collect`)."""

    def __init__(self, metrics: Metrics) -> None:
        self._m = metrics

    def collect(self) -> Iterator[Metric]:
        m = self._m
        svc = m.service
        yield from _service_level(m, svc)
        yield from _per_instance(m, svc)


def _service_level(m: Metrics, svc: Service) -> Iterator[Metric]:
    info = GaugeMetricFamily(
        "fnc_service",
        "this service (always 1), its id and versions",
        labels=["service", "prefix", "protocol", "version"],
    )
    info.add_metric([svc.id, svc.prefix, PROTOCOL_REVISION, __version__], 1)
    yield info
    instances = GaugeMetricFamily(
        "fnc_instances",
        "instances stored on this service, "
        "by state (ready: served; failed: recovery failed at start)",
        labels=["state"],
    )
    instances.add_metric(["ready"], len(svc.registry))
    instances.add_metric(["failed"], len(svc.registry.failed()))
    yield instances
    sessions = GaugeMetricFamily(
        "fnc_sessions",
        "Zenoh sessions connected to the daemon's session now, by their mode",
        labels=["mode"],
    )
    for mode, n in sorted(svc.zenoh_sessions().items()):
        sessions.add_metric([mode], n)
    yield sessions
    counters = dict(svc.counters)
    yield _counter(
        "fnc_events_published",
        "events published (instance and service keys)",
        counters.get("events", 0),
    )
    yield _counter(
        "fnc_bad_keys",
        "puts on a wildcard or malformed key (bad_key events)",
        counters.get("bad_key", 0),
    )
    yield _counter(
        "fnc_unknown_instance",
        "puts for a name this service does not host (unknown_instance events)",
        counters.get("unknown_instance", 0),
    )
    yield _counter(
        "fnc_storage_errors",
        "steps and rewards refused because they could not be "
        "journalled (code storage) or their instance failed at start (code "
        "unavailable), over the service's life",
        svc.storage_errors,
    )
    waiting = GaugeMetricFamily(
        "fnc_waiting_predicts_all",
        "predicts waiting for min_seq, every instance together (limits.max_parked)",
    )
    waiting.add_metric([], len(svc.waiters))
    yield waiting
    yield _histogram(
        "fnc_journal_fsync_seconds",
        "duration of each journal fsync (every "
        "instance; with [journal] fsync = never there are none)",
        [],
        [],
        m.fsync,
    )


def _per_instance(m: Metrics, svc: Service) -> Iterator[Metric]:
    label = ["instance"]
    families = {
        key: CounterMetricFamily(name, help_, labels=label)
        for key, (name, help_) in _COUNTER_METRICS.items()
    }
    rejections = CounterMetricFamily(
        "fnc_rejections",
        "refusals reported by events, by "
        "their code (invalid, too_large, gap, conflict, "
        "not_ready, storage, unavailable)",
        labels=["instance", "code"],
    )
    snapshots_failed = CounterMetricFamily(
        "fnc_snapshot_failures",
        "snapshot attempts that failed (disk full, fsync error)",
        labels=label,
    )
    fast_lane = CounterMetricFamily(
        "fnc_fast_lane_steps",
        "step messages of batches applied on the fast lane (plain messages read whole)",
        labels=label,
    )
    gauges = {
        "seq": GaugeMetricFamily(
            "fnc_seq", "last observed step (info seq; absent before the first)", labels=label
        ),
        "durable_seq": GaugeMetricFamily(
            "fnc_durable_seq",
            "highest step on disk (info durable_seq; absent before the first)",
            labels=label,
        ),
        "model_bytes": GaugeMetricFamily(
            "fnc_model_bytes", "approximate memory of the model (info model_bytes)", labels=label
        ),
        "history_bytes": GaugeMetricFamily(
            "fnc_history_bytes",
            "memory of the traces kept for rewards with at_seq (info history_bytes)",
            labels=label,
        ),
        "waiting_rewards": GaugeMetricFamily(
            "fnc_waiting_rewards", "rewards waiting for the step they rate (at_seq)", labels=label
        ),
        "waiting_predicts": GaugeMetricFamily(
            "fnc_waiting_predicts", "predicts waiting for min_seq (parked)", labels=label
        ),
        "storage_error": GaugeMetricFamily(
            "fnc_storage_error",
            "1 while the journal cannot be written (info storage_error), else 0",
            labels=label,
        ),
    }
    latency = HistogramMetricFamily(
        "fnc_predict_seconds",
        "predicts answered at once (not "
        "parked for min_seq): from the query reaching the "
        "daemon to its reply handed to Zenoh",
        labels=label,
    )
    for inst in svc.registry.instances():
        values = _read(inst)
        if values is None:
            continue
        name = [inst.name]
        for key, fam in families.items():
            fam.add_metric(name, values["counters"].get(key, 0))
        for code, n in sorted(values["rejections"].items()):
            rejections.add_metric([inst.name, code], n)
        snapshots_failed.add_metric(name, values["snapshot_failures"])
        fast_lane.add_metric(name, values["fast_lane_steps"])
        values["waiting_predicts"] = svc.waiters.parked(inst.name)
        for key, fam in gauges.items():
            if values[key] is not None:
                fam.add_metric(name, values[key])
        hist = m.predict_histogram(inst)
        if hist is not None:
            buckets, total = hist.read()
            latency.add_metric(name, buckets, total)
    yield from families.values()
    yield rejections
    yield snapshots_failed
    yield fast_lane
    yield from gauges.values()
    yield latency


def _read(inst: Instance) -> dict | None:
    """The numbers of one instance, taken together under its lock (as ``info`` does)."""
    if inst.deleted:
        return None
    durable_seq = inst.durable_seq
    with inst.lock:
        if inst.deleted:
            return None
        return {
            "counters": dict(inst.counters),
            "rejections": dict(inst.rejections),
            "snapshot_failures": inst.snapshot_failures,
            "fast_lane_steps": inst.fast_lane_steps,
            "seq": inst.last_seq,
            "durable_seq": durable_seq,
            "model_bytes": int(inst.model.nbytes),
            "history_bytes": int(inst.history.nbytes),
            "waiting_rewards": inst.waiting_rewards,
            "storage_error": int(inst.storage_problem() is not None),
        }


def _counter(name: str, help_: str, value: float) -> CounterMetricFamily:
    fam = CounterMetricFamily(name, help_)
    fam.add_metric([], value)
    return fam


def _histogram(
    name: str, help_: str, labels: list[str], values: list[str], hist: LatencyHistogram
) -> HistogramMetricFamily:
    fam = HistogramMetricFamily(name, help_, labels=labels)
    buckets, total = hist.read()
    fam.add_metric(values, buckets, total)
    return fam
