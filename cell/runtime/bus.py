"""Zenoh plumbing for the cell: session configuration, key expressions, QoS, liveliness.

- Sessions are peers on explicit endpoints (``tcp/127.0.0.1:PORT`` by default), multicast and
  gossip scouting off: every node listens on its own endpoint and connects to the others' (a full
  mesh, explicit). A cell over several hosts uses ``mode = "client"`` and a router
  (``deploy/zenoh-router.json5``) instead.
- Key expressions (the cell's public interface) under ``servocell/<cell>/`` (:class:`Keys`).
- Frames: congestion control DROP, priority DATA, express: a late frame is dropped, never queued,
  and subscribers keep only the newest (:class:`Latest`). Payloads above 3 kB travel through Zenoh's
  shared memory between processes of one host (on by default in Zenoh 1.x; ``shared_memory``).
- Commands (twists, operator, laser): reliable, congestion control BLOCK, priority REAL_TIME
  (operator) / INTERACTIVE_HIGH (twists, laser), express.
- Liveliness tokens ``servocell/<cell>/alive/<node>``: every node declares one; the others see a
  DELETE when its session goes away (crash, kill, close).
- Security (cell/runtime/security.py): with ``tls`` set, every endpoint is ``tls/``, each session
  presents its identity's certificate and requires the peer's (mutual TLS, the cell's CA), and
  enforces ``acl`` (Zenoh access control by certificate common name, deny by default).
- Always close sessions (:func:`open_session` is a context manager): a session left open with a
  callback subscriber keeps the interpreter from exiting.
"""

from __future__ import annotations

import collections
import contextlib
import json
import socket
import threading
import time
import dataclasses
from dataclasses import dataclass, field

import zenoh

from servocell.cell.runtime.security import TlsIdentity


@dataclass
class BusConfig:
    """Where the cell's Zenoh sessions listen and connect.

    mode: "peer" (default) or "client". listen / connect: endpoints. For a cell of spawned nodes on
    one host, :meth:`for_node` gives node i the endpoint ``base_port + i`` and connects it to all
    others. shared_memory: Zenoh's SHM transport (same-host peers)."""

    cell: str = "sim"
    mode: str = "peer"
    host: str = "127.0.0.1"
    base_port: int = 17447
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    shared_memory: bool = True
    extra: dict = field(default_factory=dict)  # raw Zenoh config keys (dotted path -> JSON value)
    tls: TlsIdentity | None = None  # mutual TLS as this identity (security.CellKeys.identity)
    acl: dict | None = None  # Zenoh access_control (security.access_control)
    # the cell asks for mTLS + ACL: the supervisor gives every session its identity when it starts
    # (keys_dir: the cell's keys; None: ephemeral ones for this run, one host only)
    secure: bool = False
    keys_dir: str | None = None

    @property
    def identity(self) -> str:
        """Who this session is on the bus: its certificate's name (``anonymous`` without TLS)."""
        return self.tls.identity if self.tls is not None else "anonymous"

    def as_identity(self, tls: TlsIdentity | None) -> "BusConfig":
        return dataclasses.replace(self, tls=tls)

    def with_free_ports(self, n_slots: int, tries: int = 200) -> "BusConfig":
        """The same mesh moved up to the first ``n_slots`` consecutive free TCP ports from base_port
        (probed by binding; keep base ports below the ephemeral range, 32768 on Linux)."""
        if self.mode != "peer" or self.listen or self.connect:
            return self
        port = self.base_port
        for _ in range(tries):
            ok = True
            for j in range(n_slots):
                sk = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                try:
                    sk.bind((self.host, port + j))
                except OSError:
                    ok = False
                    break
                finally:
                    sk.close()
            if ok:
                return dataclasses.replace(self, base_port=port, listen=[], connect=[], extra=dict(self.extra))
            port += n_slots + 1
        raise OSError(f"no {n_slots} consecutive free ports from {self.base_port} on {self.host}")

    @property
    def scheme(self) -> str:
        return "tls" if self.tls is not None or self.secure else "tcp"

    def joining(self, n_slots: int, tls: TlsIdentity | None) -> "BusConfig":
        """A session that joins a running one-host mesh of ``n_slots`` sessions without listening
        (an operator's or a monitor's), as identity ``tls``."""
        if self.mode != "peer" or self.listen or self.connect:
            return dataclasses.replace(self, tls=tls)
        return dataclasses.replace(self, tls=tls, listen=[], connect=[self.endpoint(j) for j in range(n_slots)])

    def endpoint(self, slot: int) -> str:
        return f"{self.scheme}/{self.host}:{self.base_port + slot}"

    def for_node(self, slot: int, n_slots: int) -> "BusConfig":
        """Node ``slot`` of a one-host mesh of ``n_slots`` sessions."""
        if self.mode != "peer" or self.listen or self.connect:
            return self  # explicit endpoints (e.g. a router): every node uses them as given
        return dataclasses.replace(self, listen=[self.endpoint(slot)], extra=dict(self.extra),
                                   connect=[self.endpoint(j) for j in range(n_slots) if j != slot])

    def zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.mode != "client":
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("transport/shared_memory/enabled", "true" if self.shared_memory else "false")
        if self.tls is not None:
            conf.insert_json5("transport/link/tls", json.dumps(self.tls.zenoh_tls()))
        if self.acl is not None:
            conf.insert_json5("access_control", json.dumps(self.acl))
        for k, v in self.extra.items():
            conf.insert_json5(k.replace(".", "/"), json.dumps(v))
        return conf


class Keys:
    """Key expressions of one cell (``servocell/<cell>/...``)."""

    def __init__(self, cell: str, prefix: str = "servocell") -> None:
        self.root = f"{prefix}/{cell}"

    def frame(self, camera: str) -> str:
        return f"{self.root}/camera/{camera}/frame"

    def features(self, camera: str) -> str:
        return f"{self.root}/camera/{camera}/features"

    def lines(self, camera: str) -> str:
        return f"{self.root}/camera/{camera}/lines"

    @property
    def arm_cmd(self) -> str:
        return f"{self.root}/arm/cmd"

    @property
    def arm_state(self) -> str:
        return f"{self.root}/arm/state"

    @property
    def laser_cmd(self) -> str:
        return f"{self.root}/laser/cmd"

    @property
    def laser_state(self) -> str:
        return f"{self.root}/laser/state"

    @property
    def operator(self) -> str:
        """Every operator command (subscribe): ``operator/<identity>``, one key per sender."""
        return f"{self.root}/operator/*"

    def operator_of(self, identity: str) -> str:
        """Where ``identity`` publishes its operator commands (the ACL lets it put there only)."""
        return f"{self.root}/operator/{identity}"

    def health(self, node: str = "*") -> str:
        return f"{self.root}/health/{node}"

    def alive(self, node: str = "*") -> str:
        return f"{self.root}/alive/{node}"

    def all(self) -> str:
        return f"{self.root}/**"


# --- QoS --------------------------------------------------------------------------------------

# every servocell payload is a messages.py record (24-byte header + body; HEALTH's body is JSON)
WIRE_ENCODING = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("servocell.v1")


def frame_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Newest-wins: DROP under congestion (never queue a stale frame), express."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.DATA, express=True, encoding=WIRE_ENCODING)


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Features, states, health: small, newest matters, DROP, data-high priority."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.DATA_HIGH, express=True, encoding=WIRE_ENCODING)


def command_publisher(session: zenoh.Session, key: str, realtime: bool = False) -> zenoh.Publisher:
    """Commands: reliable, BLOCK under congestion, high priority (REAL_TIME for the operator)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.INTERACTIVE_HIGH,
                                     express=True, reliability=zenoh.Reliability.RELIABLE, encoding=WIRE_ENCODING)


class Latest:
    """Newest-wins slot for a callback subscriber: the callback stores the payload bytes and wakes
    the waiting loop; older unread payloads are overwritten (counted in ``overwritten``)."""

    def __init__(self, keep_hops: int = 20000) -> None:
        self._cv = threading.Condition()
        self._data: bytes | None = None
        self._recv_ns = 0
        self.received = 0
        self.overwritten = 0
        self.shared_memory = 0  # payloads that arrived in Zenoh's shared memory (same host)
        self.hops = collections.deque(maxlen=keep_hops)  # publish -> arrival (ns), from the attachment

    def __call__(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        # one copy out of Zenoh's buffer (a shared-memory one on one host): zenoh-python 1.x gives a
        # ZShm no buffer protocol to read it in place (tests/test_bus.py)
        data = sample.payload.to_bytes()
        in_shm = sample.payload.as_shm() is not None
        sent = sent_ns(sample)
        with self._cv:
            if self._data is not None:
                self.overwritten += 1
            self._data, self._recv_ns = data, now
            self.received += 1
            self.shared_memory += in_shm
            if sent:
                self.hops.append(now - sent)
            self._cv.notify_all()

    def take(self, timeout_s: float | None = None) -> tuple[bytes, int] | None:
        """(payload, arrival monotonic ns) of the newest unread sample, waiting up to timeout_s."""
        with self._cv:
            if self._data is None and timeout_s:
                self._cv.wait(timeout_s)
            d, t = self._data, self._recv_ns
            self._data = None
            return None if d is None else (d, t)


def put(pub: zenoh.Publisher, data: bytes) -> None:
    """Publish with the publish time (monotonic ns, 8 bytes little-endian) as the attachment, so each
    subscriber can measure the hop (same host: same monotonic clock)."""
    pub.put(data, attachment=time.monotonic_ns().to_bytes(8, "little", signed=True))


def sent_ns(sample: zenoh.Sample) -> int:
    a = sample.attachment
    if a is None:
        return 0
    b = a.to_bytes()
    return int.from_bytes(b, "little", signed=True) if len(b) == 8 else 0


@contextlib.contextmanager
def open_session(cfg: BusConfig):
    """A Zenoh session that is always closed."""
    s = zenoh.open(cfg.zenoh_config())
    try:
        yield s
    finally:
        with contextlib.suppress(Exception):
            s.close()
