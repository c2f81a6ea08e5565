"""The one node skeleton every service uses.

``with NodeRuntime("phase", config) as rt:`` opens the Zenoh session; after wiring
its subscribers the node calls ``rt.ready()``, which declares the liveliness token
``exo/{device}/alive/phase``. The runtime publishes periodic status, turns SIGTERM and
SIGINT into ``rt.stop_event`` so loops can fade out and return, and on exit writes
the service's counters and metrics to ``{run.stats_dir}/{service}.json`` for the
launcher's report.
"""

from __future__ import annotations

import gc
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, TypeVar

import zenoh

from exolink import keys
from exolink.config import ExoConfig
from exolink.messages import Message, StatusReport
from exolink.zenoh_session import (
    LatestValue,
    PolledColumns,
    PolledSubscription,
    RateLimitedLog,
    TopicCounters,
    TypedPublisher,
    answer_flushes,
    flush_to_subscribers,
    make_decoding_handler,
    open_session,
)

M = TypeVar("M", bound=Message)

log = logging.getLogger(__name__)

# A starved observer (the launcher's monitor drawing the dashboard on a loaded 2-CPU
# host) was once 8 s behind the IMU stream at its end. Below the launcher's stop
# timeout (15 s), so a node that waits on a reader still exits by itself.
FLUSH_TIMEOUT_S = 10.0
# How often a main thread that only waits looks at the signals that came (wait_for_stop).
SIGNAL_CHECK_S = 0.1


def configure_logging(service: str, level: int = logging.INFO) -> None:
    logging.basicConfig(
        level=level,
        format=f"%(asctime)s {service} %(levelname)s %(name)s: %(message)s",
    )


def freeze_startup_heap() -> None:
    """Move everything start-up allocated out of the garbage collector's sight.

    A full collection walks every object: with torch loaded that is 20 ms with the GIL
    held (measured in the phase service), a stall of every thread of the process, and
    the interpreter starts one every few thousand surviving allocations. The imports,
    models and sessions of start-up live as long as the process; after ``gc.freeze()``
    a collection looks only at what the loop allocated since (docs/performance.md).
    No collection first: it would be that very stall, and the torque service calls
    this from inside its running loop (once calibrated). The freeze itself moves two
    lists, whatever their length.
    """
    gc.freeze()


class NodeRuntime:
    """Owns a service's Zenoh session, signal handling, status and exit statistics."""

    def __init__(self, service: str, config: ExoConfig, *, handle_signals: bool = True) -> None:
        self.service = service
        self.config = config
        self.stop_event = threading.Event()
        self.supervisor_gone = False  # SIGHUP: see _on_signal
        # This stack's keys: exo/{run.device}/... (exolink/keys).
        self.keys = keys.for_device(config.run.device)
        self.counters = TopicCounters()
        self.metrics: dict[str, Any] = {}
        self.state = "starting"
        self._handle_signals = handle_signals
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._publishers: list[TypedPublisher[Any]] = []
        self._status_thread: threading.Thread | None = None
        self._malformed_log = RateLimitedLog(logging.getLogger(f"exo.{service}"))
        self._closed = False
        self._previous_handlers: dict[int, Any] = {}

    # --- lifecycle ------------------------------------------------------
    def __enter__(self) -> NodeRuntime:
        # CPython hands the GIL between threads every 5 ms by default; a 1 kHz loop
        # sharing its process with Zenoh callbacks and a CAN reader thread would
        # then wait whole periods for it. A short interval bounds that wait.
        sys.setswitchinterval(self.config.run.gil_switch_interval_s)
        self._session = open_session(
            self.config.zenoh,
            self.config.run.device,
            local_operator=self.config.run.local_operator,
        )
        self._status_pub = self._session.declare_publisher(self.keys.status(self.service))
        self._status_lock = threading.Lock()  # the status thread and the control loop
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                self._previous_handlers[signum] = signal.signal(signum, self._on_signal)
        self._status_thread = threading.Thread(target=self._status_loop, name="status", daemon=True)
        self._status_thread.start()
        self.state = "running"
        log.info(
            "%s up (zenoh listen=%s connect=%s)",
            self.service,
            self.config.zenoh.listen,
            self.config.zenoh.connect,
        )
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None:
            self.metrics.setdefault("error", repr(exc))
        self.close()

    def close(self) -> None:
        """Idempotent: undeclare everything, write stats, close the session."""
        if self._closed:
            return
        self._closed = True
        self.state = "stopped"
        self.stop_event.set()
        if self._status_thread is not None:
            self._status_thread.join(timeout=2.0)
        self._publish_status()
        # Without its supervisor nobody reads this run's report: no waiting for the
        # readers to take in the last messages (up to FLUSH_TIMEOUT_S), out at once.
        if self._session is not None and self.counters.published and not self.supervisor_gone:
            self._flush()
        self.write_stats()
        for handle in reversed(self._declared):
            try:
                handle.undeclare()
            except Exception as exc:  # noqa: BLE001 - best effort at shutdown, but say so
                log.debug("undeclare failed at shutdown: %s", exc)
        if self._session is not None:
            self._session.close()
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)

    def _flush(self) -> None:
        try:
            result = flush_to_subscribers(self.session, FLUSH_TIMEOUT_S, self.keys)
        except Exception as exc:  # noqa: BLE001 - the stats must be written regardless
            log.warning("%s could not flush its subscribers: %s", self.service, exc)
            return
        self.metrics["flush"] = {
            "answered": result.answered,
            "waited_ms": round(result.waited_s * 1e3, 1),
        }
        if result.waited_s > 0.5:
            log.warning(
                "%s waited %.2f s for its subscribers to take in its last messages",
                self.service,
                result.waited_s,
            )

    def wait_for_stop(self) -> None:
        """Block until the service is asked to stop (SIGTERM, SIGINT, SIGHUP).

        In slices: the kernel may hand a signal to any thread, one of Zenoh's too, and its
        Python handler then runs only once the main thread runs Python again, which an
        untimed wait never does (an optimizer outlived its dead launcher so)."""
        while not self.stop_event.wait(SIGNAL_CHECK_S):
            pass

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if signum == signal.SIGHUP:
            # The launcher asks the kernel for SIGHUP when it dies (PR_SET_PDEATHSIG):
            # the run's supervisor is gone, nobody will stop this service or read its
            # report; it stops now, the torque service without a fade.
            self.supervisor_gone = True
            log.warning("%s: supervisor gone (SIGHUP), stopping now", self.service)
        else:
            log.info("%s received %s, stopping", self.service, signal.Signals(signum).name)
        self.stop_event.set()

    def ready(self) -> None:
        """Declare the liveliness token ``exo/{device}/alive/{service}``.

        Call it after every subscriber is declared: Zenoh delivers declarations in
        order, so a peer that sees the token also sees the subscriptions, and the
        launcher can start the data flow without losing the first samples. The
        ``exo/{device}/flush/{service}`` queryable comes first, so that peer's last samples
        are not lost either: a publisher flushes to it before closing.
        """
        self._declared.append(answer_flushes(self.session, self.service, self.keys))
        self._declared.append(
            self.session.liveliness().declare_token(self.keys.alive(self.service))
        )
        self.state = "ready"
        freeze_startup_heap()

    def wait_for_peers(self, services: list[str], timeout_s: float) -> list[str]:
        """Block until the named services are alive; return the ones still missing."""
        deadline = time.monotonic() + timeout_s
        missing = list(services)
        while missing and time.monotonic() < deadline and not self.stop_event.is_set():
            alive = {
                str(reply.ok.key_expr).rsplit("/", 1)[-1]
                for reply in self.session.liveliness().get(self.keys.all_alive, timeout=0.5)
                if reply.ok is not None
            }
            missing = [name for name in services if name not in alive]
            if missing:
                self.stop_event.wait(0.05)
        return missing

    # --- wiring ---------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("NodeRuntime used outside its with-block")
        return self._session

    def declare(self, handle: Any) -> Any:
        """Keep a Zenoh entity alive until the node closes (then undeclare it)."""
        self._declared.append(handle)
        return handle

    def publisher(self, key: str, msg_type: type[M]) -> TypedPublisher[M]:
        pub = TypedPublisher(self.session, key, msg_type, self.counters)
        self._declared.append(pub)
        return pub

    def subscribe(
        self, key: str, msg_type: type[M], callback: Any, only_keys: Iterable[str] | None = None
    ) -> None:
        """Decode, validate and count every sample; ``callback`` sees valid messages only.

        The callback runs on the subscription's own thread and must not block. One
        wildcard subscription for several topics (``only_keys`` names them) wakes one
        thread where one per topic would wake each.
        """
        handler = make_decoding_handler(
            msg_type,
            self.counters,
            callback,
            self._malformed_log,
            None if only_keys is None else frozenset(only_keys),
        )
        self._declared.append(self.session.declare_subscriber(key, handler))

    def subscribe_polled(
        self,
        key: str,
        msg_type: type[M],
        only_keys: Iterable[str] | None = None,
        capacity: int = 4096,
    ) -> PolledSubscription[M]:
        """A subscription that a loop drains itself (``drain(callback)`` each turn).

        Zenoh queues the samples without Python; no callback thread wakes, and the
        loop never trades the GIL with one. For the real-time loops, whose own tick is
        the right moment to take in what came (docs/performance.md). A full queue
        drops the oldest, counted as sequence gaps like any loss.
        """
        handler = make_decoding_handler(
            msg_type,
            self.counters,
            None,
            self._malformed_log,
            None if only_keys is None else frozenset(only_keys),
        )
        subscriber = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._declared.append(subscriber)
        wake_key = next(iter(only_keys)) if only_keys else key

        def wake() -> None:
            self.session.put(wake_key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)

        return PolledSubscription(subscriber, handler, wake)

    def subscribe_columns(
        self,
        key: str,
        msg_type: type[M],
        only_keys: Iterable[str] | None = None,
        capacity: int = 4096,
    ) -> PolledColumns:
        """``subscribe_polled`` for a stream a loop takes in bulk, as numpy rows
        (``PolledColumns``; the types of ``message_columns.COLUMN_TYPES``)."""
        subscriber = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._declared.append(subscriber)
        return PolledColumns(
            subscriber,
            msg_type,
            self.counters,
            self._malformed_log,
            None if only_keys is None else frozenset(only_keys),
        )

    def subscribe_latest(self, key: str, msg_type: type[M]) -> LatestValue[M]:
        latest: LatestValue[M] = LatestValue()
        self.subscribe(key, msg_type, latest.set)
        return latest

    # --- reporting ------------------------------------------------------
    def _status_loop(self) -> None:
        period = self.config.run.status_period_s
        while not self.stop_event.wait(period):
            self._publish_status()

    _status_seq = 0

    def publish_event(self, event: dict[str, Any]) -> None:
        """Publish a status report carrying ``event`` now (safety transitions must be
        seen when they happen, not up to a status period later)."""
        self._publish_status([event])

    def _publish_status(self, events: list[dict[str, Any]] | None = None) -> None:
        with self._status_lock:
            self._status_seq += 1
            seq = self._status_seq
        snapshot = self.counters.snapshot()
        report = StatusReport(
            service=self.service,
            state=self.state,
            seq=seq,
            stamp_ns=time.time_ns(),
            counters={
                "published": sum(snapshot["published"].values()),
                "received": sum(snapshot["received"].values()),
                "malformed": sum(snapshot["malformed"].values()),
                "gaps": sum(snapshot["gaps"].values()),
            },
            events=events or [],
        )
        try:
            self._status_pub.put(report.encode())
        except Exception as exc:  # noqa: BLE001 - the session may already be closing
            log.debug("status publish failed: %s", exc)

    def stats(self) -> dict[str, Any]:
        return {"service": self.service, **self.counters.snapshot(), "metrics": self.metrics}

    def write_stats(self) -> Path | None:
        if self.config.run.stats_dir is None:
            return None
        path = Path(self.config.run.stats_dir) / f"{self.service}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.stats(), indent=2, default=_json_default))
        tmp.replace(path)
        return path


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    return str(value)
