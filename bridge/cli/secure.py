"""``secure init`` and ``secure show``: the credentials and access control of a secured
deployment (docs/security.md)."""

from __future__ import annotations

import json
from typing import Any

from omniwheel.bridge.cli.common import UsageError, add_json, positive_int, robot_id

__all__ = ["register"]


def cmd_secure_init(args) -> int:
    """``omniwheel secure init``: write a deployment's credentials and access control."""
    from omniwheel.bridge.deployment.access import init_deployment

    try:
        done = init_deployment(args.dir, ids=args.id or ["r1"], tls=args.tls,
                               prefix=args.prefix, endpoint=args.listen, hosts=args.host,
                               days=args.days, force=args.force, rotate=args.rotate)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print(json.dumps(done))
        return 0
    kept = len(done["identities"]) - sum(1 for w in done["written"]
                                         if w.startswith("credentials/"))
    print(f"{done['root']}: {done['transport']} deployment for {', '.join(done['ids'])} on "
          f"{done['endpoint']}; {len(done['written'])} files written"
          + (f", {kept} identities' secrets kept" if kept else ""))
    print(f"  router:  omniwheel router --secure {done['root']}")
    print(f"  all:     omniwheel up --secure {done['root']}"
          + "".join(f" --id {i}" for i in done["ids"]))
    print("  secrets: credentials/ and secrets/ (mode 0600); hand each process only its own "
          "file (docs/security.md)")
    return 0


def cmd_secure_show(args) -> int:
    """``omniwheel secure show``: a deployment's identities and what each may do."""
    from omniwheel.bridge.deployment.access import ROLES, grants, identities_for, load_deployment

    try:
        dep = load_deployment(args.dir)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    rows: list[dict[str, Any]] = []
    for ident in identities_for(dep.ids):
        path = dep.root / "credentials" / f"{ident.name}.json"
        rows.append({"name": ident.name, "role": ident.role, "robot": ident.robot,
                     "credentials": str(path) if path.exists() else None,
                     "may": grants(ident, dep.prefix)["send"]})
    if args.json:
        print(json.dumps({"root": str(dep.root), "transport": dep.transport,
                          "endpoint": dep.endpoint, "prefix": dep.prefix, "ids": list(dep.ids),
                          "identities": rows}))
        return 0
    print(f"{dep.root}: {dep.transport} on {dep.endpoint}, robots {', '.join(dep.ids)}")
    for r in rows:
        acts = "; ".join(f"{m} {', '.join(k)}" for m, k in r["may"].items())
        print(f"  {r['name']:<16} {ROLES[r['role']]['doc']}"
              + ("" if r["credentials"] else "  [credentials missing]"))
        print(f"  {'':<16} may send: {acts}")
    return 0


def register(sub, parser_class) -> None:
    """The ``secure`` commands."""
    sec = sub.add_parser("secure", help="secured deployments: credentials and access control")
    sec_sub = sec.add_subparsers(dest="secure_command", required=True, metavar="COMMAND",
                                 parser_class=parser_class)
    init = sec_sub.add_parser("init", help="write a deployment: router config with the ACL, "
                                           "credentials per role and robot")
    init.add_argument("dir", metavar="DIR", help="the deployment directory (created)")
    init.add_argument("--id", type=robot_id, action="append",
                      help="robot id (repeatable; default r1; ids already there are kept)")
    init.add_argument("--tls", action="store_true",
                      help="mutual TLS: a CA, a router certificate and one client certificate "
                           "per identity, instead of user/password")
    init.add_argument("--listen", metavar="ENDPOINT",
                      help="the router's endpoint (default tcp/127.0.0.1:7447, with --tls "
                           "tls/localhost:7447)")
    init.add_argument("--host", action="append", default=[], metavar="NAME",
                      help="with --tls: a name or address the router certificate is valid for "
                           "(repeatable; localhost, 127.0.0.1 and ::1 always)")
    init.add_argument("--days", type=positive_int, default=365,
                      help="with --tls: certificate validity (default 365)")
    init.add_argument("--rotate", action="append", default=[], metavar="NAME",
                      help="issue new credentials for this identity (repeatable), e.g. "
                           "controller-r1")
    init.add_argument("--force", action="store_true",
                      help="replace every existing secret (all credentials are re-issued)")
    init.add_argument("--prefix", default="omniwheel", help="key prefix (default omniwheel)")
    add_json(init, "print what was written as JSON")
    init.set_defaults(func=cmd_secure_init)
    show = sec_sub.add_parser("show", help="a deployment's identities and what each may do")
    show.add_argument("dir", metavar="DIR", help="the deployment directory")
    add_json(show)
    show.set_defaults(func=cmd_secure_show)
