"""The network of a cell over hosts, emulated on loopback for fault campaigns (bench/faults.py,
tests/test_faults.py): a Zenoh router in its own process (:class:`RouterProcess`, so that it can be
killed) and a TCP link between a session and the router that can be cut (:class:`TcpLink`)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing as mp
import os
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass

import zenoh
from servocell.cell.runtime.security import init_keys, router_config
from servocell.cell.runtime.supervisor import RUNTIME


def _router_main(conf_json: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    session = zenoh.open(zenoh.Config.from_json5(conf_json))  # noqa: F841 - kept open: the router
    while True:  # until SIGTERM (close) or SIGKILL (the fault): no shared lock a kill could leave held
        time.sleep(3600)


class RouterProcess:
    """A Zenoh router (a Python session in router mode, e.g. on security.router_config's dict) in a
    spawned process; ``kill()`` is the router host going down. Always close it."""

    def __init__(self, config: dict, endpoint: str, timeout_s: float = 30.0) -> None:
        self.endpoint = endpoint
        self.proc = mp.get_context("spawn").Process(target=_router_main, args=(json.dumps(config),), daemon=True,
                                                    name="servocell-router")
        self.proc.start()
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        end = time.monotonic() + timeout_s
        while True:  # listening?
            with contextlib.suppress(OSError), socket.create_connection((host, int(port)), timeout=0.2):
                break
            if not self.proc.is_alive() or time.monotonic() > end:
                self.close()
                raise RuntimeError(f"the router did not listen on {endpoint} (exit code {self.proc.exitcode})")
            time.sleep(0.05)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def kill(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.join(3.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)


class TcpLink:
    """A TCP relay from ``listen_port`` (on ``host``) to ``upstream`` (host, port): the link between a
    session and its router. ``cut()`` closes every connection and refuses new ones (a cable pulled,
    the peer's stack resets); ``stall()`` stops relaying without closing anything (packets lost on
    the way: the sessions learn of it only when their lease expires); ``restore()`` relays again."""

    def __init__(self, upstream: tuple[str, int], host: str = "127.0.0.1", listen_port: int = 0) -> None:
        self.upstream = upstream
        self._lsock = socket.create_server((host, listen_port))
        self.host, self.port = self._lsock.getsockname()[:2]
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._relay = threading.Event()
        self._relay.set()
        self._accepting = True
        self._closed = False
        threading.Thread(target=self._accept, daemon=True, name="tcp-link").start()

    def endpoint(self, scheme: str = "tls") -> str:
        return f"{scheme}/{self.host}:{self.port}"

    def _accept(self) -> None:
        while not self._closed:
            try:
                a, _ = self._lsock.accept()
            except OSError:
                return
            if not self._accepting:
                a.close()
                continue
            try:
                b = socket.create_connection(self.upstream, timeout=2.0)
            except OSError:
                a.close()
                continue
            for s in (a, b):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns += [a, b]
            threading.Thread(target=self._pump, args=(a, b), daemon=True).start()
            threading.Thread(target=self._pump, args=(b, a), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                if not self._relay.is_set():  # stalled: read nothing, the sender's buffers fill up
                    if self._closed:
                        return
                    self._relay.wait(0.1)
                    continue
                if not select.select([src], [], [], 0.1)[0] or not self._relay.is_set():
                    continue  # (stalled while it waited: the data stays unread)
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except (OSError, ValueError):  # ValueError: select on a socket cut() closed
            pass
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> None:
        self._accepting = False
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
                s.close()  # linger 0: a reset, as a peer's stack that lost the link

    def stall(self) -> None:
        self._relay.clear()

    def restore(self) -> None:
        self._accepting = True
        self._relay.set()

    def close(self) -> None:
        self._closed = True
        self.cut()
        with contextlib.suppress(OSError):
            self._lsock.close()
        self._relay.set()


@dataclass
class RouterLayout:
    """A cell over two hosts, emulated on loopback: every session a client of one router (mTLS, the
    cell's ACL on the router), the ``apart`` nodes (the other host) reaching it through a
    :class:`TcpLink`. Pass ``node_connect`` to supervisor.Cell; always close it (after the cell)."""

    router: RouterProcess
    link: TcpLink
    node_connect: dict

    def close(self) -> None:
        self.link.close()
        self.router.close()


def router_layout(plan, keys_dir: str | os.PathLike, port: int, apart=("arm",)) -> RouterLayout:
    """Make ``plan`` (cell/runtime/plan.CellPlan) a router cell: the cell's keys in ``keys_dir`` (a
    new directory), its router listening on tls/127.0.0.1:``port``; the nodes ``apart`` connect
    through a link that can be cut, the others straight to the router."""
    names = [sp.name for sp in plan.specs]
    keys = init_keys(keys_dir, plan.bus.cell, [RUNTIME, "operator", "monitor", *names], days=1.0)
    ep = f"tls/127.0.0.1:{port}"
    router = RouterProcess(router_config(keys, [ep]), ep)
    try:
        link = TcpLink(("127.0.0.1", port))
    except BaseException:
        router.close()
        raise
    plan.bus = dataclasses.replace(plan.bus, mode="client", connect=[ep], keys_dir=str(keys_dir), secure=True)
    return RouterLayout(router, link, {n: [link.endpoint()] for n in apart})
