"""Who may talk on a cell's bus: a per-cell certificate authority, one certificate per identity, and
a Zenoh access-control list by role, deny by default.

Every session of a secure cell (the default) speaks mutual TLS (``tls/`` endpoints, ``enable_mtls``):
it presents its identity's certificate, signed by the cell's CA, and refuses a peer whose certificate
the CA did not sign. The certificate's common name is the identity (``servo``, ``arm``,
``camera_cam0``, ``operator``, ``monitor``...), and every session enforces the same ACL
(:func:`access_control`): an identity may put only on the keys its role publishes and subscribe
only to the keys its role reads. So a sample that arrives on ``arm/cmd`` came from the servo core,
and one on ``operator/<identity>`` from that identity: the key is the provenance, and the ACL is
what makes it true (Zenoh itself carries no sender identity to the application).

Keys on disk (:class:`CellKeys`): a directory of mode 0700 holding ``ca.pem``, ``ca.key``,
``<identity>.pem`` and ``<identity>.key`` (private keys mode 0600) and ``cell.json`` (the cell's
name). ``servocell keys init --cell NAME DIR`` writes one for a real cell; a cell on one host with
no keys configured gets ephemeral ones at start (:func:`ephemeral_keys`), removed when it closes
(and, if it was killed, at the next start of a cell).

Certificates are made with the ``cryptography`` package (ECDSA P-256, SHA-256), no hand-written
cryptography.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path

from servocell.drivers.files import run_directory, write_atomic

CA_FILE, CA_KEY_FILE, CELL_FILE = "ca.pem", "ca.key", "cell.json"
PRIVATE_MODE, DIR_MODE = 0o600, 0o700
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
EPHEMERAL_PREFIX = "servocell-keys-"

# --- roles ------------------------------------------------------------------------------------
# Keys relative to servocell/<cell>/; "{id}" is the identity itself. Every identity also publishes
# health/{id} and its liveliness token alive/{id}, and may watch alive/**.
ROLE_PUBLISHES: dict[str, tuple[str, ...]] = {
    "camera": ("camera/*/frame",),
    "tracker": ("camera/*/features", "camera/*/lines"),
    "servo": ("arm/cmd", "operator/{id}"),  # a lines servo stops the cell when its edges are lost
    "arm": ("arm/state", "operator/{id}"),  # the arm node broadcasts a latched stop
    "laser": ("laser/state",),
    "runtime": ("operator/{id}",),
    "operator": ("operator/{id}", "laser/cmd"),  # the laser's owner: the operator
    "monitor": (),  # recorders, viewers, third-party monitors: they read only
}
ROLE_READS: dict[str, tuple[str, ...]] = {
    "camera": ("operator/*",),
    "tracker": ("camera/*/frame", "operator/*", "laser/state"),
    "servo": ("camera/*/features", "camera/*/lines", "operator/*", "laser/state", "arm/state"),
    "arm": ("arm/cmd", "operator/*"),
    "laser": ("laser/cmd", "operator/*"),
    "runtime": ("**",),
    "operator": ("**",),
    "monitor": ("**",),
}
# who may ARM / RESUME the cell (every identity that may publish operator/{id} may STOP it)
ARMING_ROLES = ("runtime", "operator")


def role_of(identity: str) -> str:
    """The role of an identity: its name up to the first '_' (camera_cam0 -> camera, operator_2 -> operator)."""
    role = identity.split("_", 1)[0]
    if role not in ROLE_PUBLISHES:
        raise ValueError(f"identity {identity!r}: no role {role!r} (roles: {', '.join(ROLE_PUBLISHES)})")
    return role


class SecurityError(ValueError):
    """A cell's keys are missing, unreadable, of another cell, or not private."""


# --- keys on disk -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TlsIdentity:
    """What one Zenoh session needs for mutual TLS: the cell's CA and its own certificate and key."""

    identity: str
    ca: str
    cert: str
    key: str

    def zenoh_tls(self) -> dict:
        return {"root_ca_certificate": self.ca, "enable_mtls": True,
                "listen_private_key": self.key, "listen_certificate": self.cert,
                "connect_private_key": self.key, "connect_certificate": self.cert}


@dataclass(frozen=True)
class CellKeys:
    """A cell's key directory (see the module docstring)."""

    directory: Path
    cell: str

    @classmethod
    def load(cls, directory: str | os.PathLike, cell: str) -> "CellKeys":
        """Open DIR for cell ``cell``: refused (SecurityError) when it is missing, of another cell, or
        readable by others."""
        d = Path(directory).expanduser()
        meta = d / CELL_FILE
        if not meta.is_file():
            raise SecurityError(f"{d}: no cell keys here ({CELL_FILE} missing): create them with "
                                f"`servocell keys init --cell {cell} {d}`")
        try:
            info = json.loads(meta.read_text())
            found = info["cell"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SecurityError(f"{meta}: unreadable ({exc})") from None
        if found != cell:
            raise SecurityError(f"{d}: keys of cell {found!r}, not of cell {cell!r}")
        mode = d.stat().st_mode & 0o777
        if mode & 0o077:
            raise SecurityError(f"{d}: mode {mode:o} lets others read the cell's keys: chmod 700 {d}")
        return cls(d, cell)

    def identity(self, identity: str) -> TlsIdentity:
        cert, key = self.directory / f"{identity}.pem", self.directory / f"{identity}.key"
        if not cert.is_file() or not key.is_file():
            raise SecurityError(f"{self.directory}: no certificate for identity {identity!r} "
                                f"(`servocell keys add --cell {self.cell} {self.directory} {identity}`)")
        mode = key.stat().st_mode & 0o777
        if mode & 0o077:
            raise SecurityError(f"{key}: mode {mode:o}: a private key must be 0600 (chmod 600 {key})")
        return TlsIdentity(identity, str(self.directory / CA_FILE), str(cert), str(key))

    def identities(self) -> list[str]:
        return sorted(p.stem for p in self.directory.glob("*.key") if p.name != CA_KEY_FILE)


def _x509():
    # cryptography is imported when keys are made or loaded only: the CLI parser stays light
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_private(path: Path, data: bytes) -> None:
    write_atomic(path, data)
    os.chmod(path, PRIVATE_MODE)


def _key_pem(key) -> bytes:
    _, _, serialization, _, _, _ = _x509()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _load_ca(directory: Path):
    x509, _, serialization, _, _, _ = _x509()
    try:
        ca = x509.load_pem_x509_certificate((directory / CA_FILE).read_bytes())
        ca_key = serialization.load_pem_private_key((directory / CA_KEY_FILE).read_bytes(), password=None)
    except (OSError, ValueError) as exc:
        raise SecurityError(f"{directory}: the cell's CA is unreadable ({exc})") from None
    return ca, ca_key


def init_keys(directory: str | os.PathLike, cell: str, identities, hosts=(), days: float = 365.0) -> CellKeys:
    """A new CA for ``cell`` and a certificate per identity in ``directory`` (created 0700; refused if
    it already holds keys). ``hosts``: names / addresses the listening sessions are reached at, besides
    loopback (subject alternative names of every certificate)."""
    d = Path(directory).expanduser()
    if (d / CELL_FILE).exists() or (d / CA_FILE).exists():
        raise SecurityError(f"{d}: already holds cell keys (add identities with `servocell keys add`)")
    if not cell or "/" in cell:
        raise SecurityError(f"cell name {cell!r}: must be non-empty and contain no '/'")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, DIR_MODE)
    x509, hashes, serialization, ec, _, NameOID = _x509()
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"servocell cell {cell} CA")])
    ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write_private(d / CA_KEY_FILE, _key_pem(ca_key))
    write_atomic(d / CA_FILE, ca.public_bytes(serialization.Encoding.PEM))
    write_atomic(d / CELL_FILE, json.dumps({"cell": cell, "hosts": list(hosts), "days": days}) + "\n")
    keys = CellKeys(d, cell)
    for ident in identities:
        add_identity(keys, ident, hosts, days)
    return keys


def add_identity(keys: CellKeys, identity: str, hosts=(), days: float = 365.0) -> TlsIdentity:
    """A certificate for ``identity`` signed by the cell's CA (its role checked: :func:`role_of`)."""
    role_of(identity)
    x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID = _x509()
    ca, ca_key = _load_ca(keys.directory)
    now = datetime.datetime.now(datetime.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    sans = []
    for h in (*LOOPBACK_NAMES, *hosts):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, identity)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_private(keys.directory / f"{identity}.key", _key_pem(key))
    write_atomic(keys.directory / f"{identity}.pem", cert.public_bytes(serialization.Encoding.PEM))
    return keys.identity(identity)


def ephemeral_keys(cell: str, identities, root: str | None = None) -> CellKeys:
    """Keys for one run of a one-host cell, in a fresh private temporary directory whose name carries
    this process's pid (drivers.files.run_directory: a killed run's are removed at the next start)."""
    d = run_directory(f"{EPHEMERAL_PREFIX}{cell}-", root)
    os.rmdir(d)  # init_keys creates it 0700
    return init_keys(d, cell, identities, days=2.0)


# --- the access-control list --------------------------------------------------------------------


def _rights(role: str, identity: str) -> tuple[list[str], list[str]]:
    pubs = [k.format(id=identity) for k in ROLE_PUBLISHES[role]] + [f"health/{identity}"]
    return pubs, [k.format(id=identity) for k in ROLE_READS[role]]


def access_control(cell: str, identities, prefix: str = "servocell") -> dict:
    """Zenoh ``access_control`` for a cell: deny by default; each identity (a certificate common name)
    may put on the keys its role publishes and subscribe to those it reads (:data:`ROLE_PUBLISHES`,
    :data:`ROLE_READS`), declare its own liveliness token and watch the others'.

    In Zenoh's terms, publishing K is an ingress put (from that identity) and an egress subscriber
    declaration (to it: the publisher learns who listens, on any key: subscriptions use wildcards);
    reading K is an ingress subscriber
    declaration and an egress put."""
    root = f"{prefix}/{cell}"
    rules, subjects, policies = [], [], []

    def rule(rid, flows, messages, keys):
        rules.append({"id": rid, "permission": "allow", "flows": flows, "messages": messages,
                      "key_exprs": [f"{root}/{k}" for k in keys]})
        return rid

    watch = rule("watch_alive", ["ingress", "egress"],
                 ["declare_liveliness_subscriber", "liveliness_query", "liveliness_token", "reply"], ["alive/**"])
    for ident in sorted(set(identities)):
        role = role_of(ident)
        pubs, reads = _rights(role, ident)
        own = [rule(f"{ident}_put", ["ingress"], ["put", "delete"], pubs),
               # a publisher sends only once it knows a subscriber matches, and subscribers may use
               # wildcards (health/*, **): every identity may learn every subscription (metadata only)
               rule(f"{ident}_put_learns", ["egress"], ["declare_subscriber"], ["**"]),
               rule(f"{ident}_token", ["ingress"], ["liveliness_token"], [f"alive/{ident}"])]
        if reads:
            own += [rule(f"{ident}_read", ["ingress"], ["declare_subscriber"], reads),
                    rule(f"{ident}_read_gets", ["egress"], ["put", "delete"], reads)]
        subjects.append({"id": ident, "cert_common_names": [ident]})
        policies.append({"rules": [watch, *own], "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def operator_source(key: str) -> str:
    """The identity an operator command came from: the last part of its key (operator/<identity>)."""
    return key.rsplit("/", 1)[-1]


def may_arm(source: str) -> bool:
    """An ARM or RESUME counts only from the runtime or an operator identity."""
    try:
        return role_of(source) in ARMING_ROLES
    except ValueError:
        return False


def is_loopback(host: str) -> bool:
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def router_config(keys: CellKeys, listen: list[str], identity: str = "runtime") -> dict:
    """A Zenoh router's configuration for a cell spread over hosts (zenohd -c FILE, or
    zenoh.Config.from_json5 in Python): mTLS listeners with the cell's CA, the cell's ACL, no
    scouting. The router presents ``identity``'s certificate (its host must be in its names)."""
    bad = [e for e in listen if not e.startswith("tls/")]
    if bad:
        raise SecurityError(f"router endpoint {bad[0]!r}: a cell's router listens on tls/HOST:PORT only")
    tls = keys.identity(identity)
    return {"mode": "router", "listen": {"endpoints": list(listen)}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": {"root_ca_certificate": tls.ca, "enable_mtls": True,
                                           "listen_private_key": tls.key, "listen_certificate": tls.cert,
                                           "connect_private_key": tls.key, "connect_certificate": tls.cert}}},
            "access_control": access_control(keys.cell, keys.identities()),
            "plugins_loading": {"enabled": False}}
