"""``servocell keys init | add | show``: a cell's certificate authority and one certificate per identity
(cell/runtime/security.py), for a cell whose nodes are on several hosts or whose operators connect from
other terminals. A one-host cell with no ``[zenoh] keys`` makes ephemeral ones at each start."""

from __future__ import annotations

import sys

DEFAULT_IDENTITIES = ("runtime", "camera_cam0", "tracker", "servo", "arm", "laser", "operator", "monitor")


def register(subparsers) -> None:
    p = subparsers.add_parser("keys", description="A cell's keys: a CA of its own and a certificate per identity "
                              "(the node names of the cell, operators, monitors). Private keys are written 0600 in a "
                              "0700 directory; point the cell's TOML at it with [zenoh] keys = \"DIR\". A role is the "
                              "identity's name up to the first '_' (camera_cam0: camera; operator_alice: operator).")
    sub = p.add_subparsers(dest="keys_command", required=True)
    i = sub.add_parser("init", help="create the CA and the identities' certificates in a new directory")
    i.add_argument("directory", help="where the keys go (created 0700; refused if it already holds keys)")
    i.add_argument("--cell", required=True, help="the cell's name ([cell] name): the keys serve that cell only")
    i.add_argument("--identity", action="append", default=None, metavar="NAME",
                   help=f"an identity (repeat; default: {', '.join(DEFAULT_IDENTITIES)})")
    i.add_argument("--host", action="append", default=[], metavar="HOST",
                   help="a name or address a node or router is reached at, besides loopback (repeat)")
    i.add_argument("--days", type=float, default=365.0, help="validity of the certificates (default 365)")
    i.set_defaults(func=_init)
    a = sub.add_parser("add", help="add identities to existing keys (signed by their CA)")
    a.add_argument("directory")
    a.add_argument("identity", nargs="+")
    a.add_argument("--cell", required=True)
    a.add_argument("--host", action="append", default=[], metavar="HOST")
    a.add_argument("--days", type=float, default=365.0)
    a.set_defaults(func=_add)
    r = sub.add_parser("router-config", help="write the Zenoh router configuration of a cell over several hosts "
                       "(mTLS listener, the cell's ACL): zenohd -c OUT")
    r.add_argument("directory")
    r.add_argument("--cell", required=True)
    r.add_argument("--listen", action="append", required=True, metavar="tls/HOST:PORT",
                   help="the router's endpoint on the cell network (repeat)")
    r.add_argument("--out", required=True, help="the JSON5 file to write (atomically)")
    r.set_defaults(func=_router_config)
    s = sub.add_parser("show", help="list the identities and what each may publish")
    s.add_argument("directory")
    s.add_argument("--cell", required=True)
    s.set_defaults(func=_show)


def _init(args) -> int:
    from servocell.cell.runtime.security import SecurityError, init_keys

    try:
        keys = init_keys(args.directory, args.cell, args.identity or DEFAULT_IDENTITIES, args.host, args.days)
    except (SecurityError, ValueError) as exc:
        print(f"servocell keys init: {exc}", file=sys.stderr)
        return 2
    print(f"cell {args.cell!r}: CA and {len(keys.identities())} identities in {keys.directory}: "
          f"{', '.join(keys.identities())}")
    print(f"next: [zenoh] keys = \"{keys.directory}\" in the cell's TOML; keep ca.key offline once every "
          f"identity is made")
    return 0


def _add(args) -> int:
    from servocell.cell.runtime.security import CellKeys, SecurityError, add_identity

    try:
        keys = CellKeys.load(args.directory, args.cell)
        for ident in args.identity:
            add_identity(keys, ident, args.host, args.days)
    except (SecurityError, ValueError) as exc:
        print(f"servocell keys add: {exc}", file=sys.stderr)
        return 2
    print(f"added {', '.join(args.identity)} to {keys.directory}")
    return 0


def _router_config(args) -> int:
    import json

    from servocell.cell.runtime.security import CellKeys, SecurityError, router_config
    from servocell.drivers.files import write_atomic

    try:
        conf = router_config(CellKeys.load(args.directory, args.cell), args.listen)
    except SecurityError as exc:
        print(f"servocell keys router-config: {exc}", file=sys.stderr)
        return 2
    write_atomic(args.out, "// servocell keys router-config: the router of cell "
                 f"{args.cell!r} (mTLS, access control by role)\n" + json.dumps(conf, indent=2) + "\n")
    print(f"wrote {args.out}: zenohd -c {args.out}; every node: [zenoh] mode = \"client\", "
          f"connect = {json.dumps(args.listen)}, keys = \"{args.directory}\"")
    return 0


def _show(args) -> int:
    from servocell.cell.runtime.security import ROLE_PUBLISHES, CellKeys, SecurityError, role_of

    try:
        keys = CellKeys.load(args.directory, args.cell)
    except SecurityError as exc:
        print(f"servocell keys show: {exc}", file=sys.stderr)
        return 2
    for ident in keys.identities():
        try:
            role = role_of(ident)
        except ValueError as exc:
            print(f"{ident:14s} {exc}")
            continue
        pubs = [k.format(id=ident) for k in ROLE_PUBLISHES[role]] + [f"health/{ident}"]
        print(f"{ident:14s} role {role:9s} publishes {', '.join(pubs)}")
    return 0
