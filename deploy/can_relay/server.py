"""The relay's socket loop: one thread, non-blocking sockets, one ``epoll`` wait.

The stock python-can-remote server gives every client two threads and a python-can
``virtual`` bus, and every frame costs a ``select``, three ``recv`` calls, a
per-byte unmasking loop, a ``deepcopy`` per receiver and a thread hand-off; at the
stack's 3 frames per millisecond that was half of one of this host's two CPUs.
Here a readable socket is drained with one ``recv``, its frames are relayed by
:class:`~deploy.can_relay.core.RelayCore`, and each receiver gets one ``send`` per
wake-up. A receiver whose socket is full keeps its bytes in its bounded outbound
buffer and is written when it becomes writable; nobody else waits for it.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import signal
import socket
import time
from types import FrameType

from deploy.can_relay.core import DEFAULT_MAX_PENDING, RelayCore

log = logging.getLogger(__name__)

RECV_BYTES = 256 * 1024
# The bus secret, from the environment (never the command line, which `ps` shows).
SECRET_ENV = "EXO_CAN_SECRET"
# The stack needs a handful of clients; a process that opens connections without end
# must not exhaust the relay's file descriptors.
MAX_CLIENTS = 64


class RelayServer:
    def __init__(
        self,
        host: str,
        port: int,
        channel: str,
        max_pending: int | None = None,
        secret: str | None = None,
    ) -> None:
        self.core = RelayCore(channel, time.time, max_pending or DEFAULT_MAX_PENDING, secret=secret)
        self.clients_refused = 0
        self._listener = socket.create_server((host, port), backlog=16, reuse_port=False)
        self._listener.setblocking(False)
        self.address = self._listener.getsockname()
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, None)
        self._sockets: dict[int, socket.socket] = {}
        self._running = True

    def stop(self, *_: object) -> None:
        self._running = False

    def serve(self) -> None:
        log.info("CAN relay listening on %s:%d, channel %r", *self.address[:2], self.core.channel)
        try:
            while self._running:
                for key, events in self._selector.select(timeout=0.5):
                    if key.data is None:
                        self._accept()
                        continue
                    cid = key.data
                    if events & selectors.EVENT_READ:
                        self._read(cid)
                    if cid in self._sockets and events & selectors.EVENT_WRITE:
                        self._write(cid)
                self._flush_all()
        finally:
            self.close()

    def close(self) -> None:
        for cid in list(self._sockets):
            self._drop(cid, "relay stopping")
        with contextlib.suppress(KeyError, ValueError):
            self._selector.unregister(self._listener)
        self._listener.close()
        self._selector.close()
        log.info("CAN relay stopped after %d frames", self.core.frames_relayed)

    # --- sockets --------------------------------------------------------------
    def _accept(self) -> None:
        try:
            sock, peer = self._listener.accept()
        except BlockingIOError:
            return
        if len(self._sockets) >= MAX_CLIENTS:
            self.clients_refused += 1
            if self.clients_refused <= 5 or self.clients_refused % 1000 == 0:
                log.warning(
                    "refused a client from %s:%d: %d clients already (%d refused)",
                    *peer[:2],
                    MAX_CLIENTS,
                    self.clients_refused,
                )
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        cid = self.core.connect()
        self._sockets[cid] = sock
        self._selector.register(sock, selectors.EVENT_READ, cid)
        log.info("client %d connected from %s:%d", cid, *peer[:2])

    def _read(self, cid: int) -> None:
        sock = self._sockets[cid]
        try:
            data = sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(cid, f"read failed: {exc}")
            return
        if not data:
            self._drop(cid, "connection closed by the client")
            return
        self.core.receive(cid, data)

    def _flush_all(self) -> None:
        """After a round of reads: everything relayed goes out in one send per client."""
        for cid in list(self._sockets):
            if self.core.finished(cid):
                self._drop(cid, self.core.clients[cid].close_reason)
            elif self.core.take_output(cid):
                self._write(cid)

    def _write(self, cid: int) -> None:
        sock = self._sockets[cid]
        pending = self.core.take_output(cid)
        if pending:
            try:
                n = sock.send(pending)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                self._drop(cid, f"write failed: {exc}")
                return
            self.core.sent(cid, n)
        if self.core.finished(cid):
            self._drop(cid, self.core.clients[cid].close_reason)
            return
        wanted = selectors.EVENT_READ | (selectors.EVENT_WRITE if pending else 0)
        if self._selector.get_key(sock).events != wanted:
            self._selector.modify(sock, wanted, cid)

    def _drop(self, cid: int, reason: str) -> None:
        sock = self._sockets.pop(cid)
        client = self.core.disconnect(cid)
        with contextlib.suppress(KeyError, ValueError):
            self._selector.unregister(sock)
        sock.close()
        if client is not None:
            log.info(
                "client %d gone (%s): %d frames in, %d out, %d dropped, %d malformed",
                cid,
                reason or "closed",
                client.frames_in,
                client.frames_out,
                client.dropped,
                client.malformed,
            )


def run(
    host: str, port: int, channel: str, max_pending: int | None = None, secret: str | None = None
) -> int:
    server = RelayServer(host, port, channel, max_pending, secret)
    if secret is None:
        log.warning("no bus secret (%s): any process on this machine may use the bus", SECRET_ENV)

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        server.stop()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    server.serve()
    return 0
