"""``pitdispatch acl``: the Zenoh router config of a site, with access control made from it.

Writes a JSON5 router config (TLS with client certificates, or user/password
authentication) whose ``access_control`` section is
:func:`dispatcher.acl.access_control` for the site's fleet, and, with
``--names FILE``, the identities to issue certificates or passwords for (one
per line: ``deploy/zenoh/make-certs.sh DIR ROUTER_NAMES @FILE``). Adding a
truck to the site and running it again adds exactly that truck's rules.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dispatcher.cli.args import Subparsers, add_verbose, setting_default
from dispatcher.cli.output import error_of, fail, note, out
from dispatcher.protocol import ErrorCode

__all__ = ["add", "router_config_text"]

CERTS = "/etc/pitdispatch/certs"
USERS = "/etc/pitdispatch/zenoh/users.txt"


def _names(text: str) -> list[str]:
    return [n.strip() for n in text.split(",") if n.strip()]


def add(subparsers: Subparsers) -> None:
    """Add the ``acl`` subcommand."""
    p = subparsers.add_parser("acl", help="write a site's Zenoh router config with access "
                                          "control made from its fleet (deny by default)")
    p.add_argument("--site", default=setting_default("site"), metavar="NAME|FILE",
                   help="built-in site or site .toml (default %(default)s)")
    p.add_argument("--prefix", default=setting_default("prefix"),
                   help="key prefix (default %(default)s)")
    p.add_argument("--auth", choices=("mtls", "usrpwd"), default="mtls",
                   help="how clients are known: certificate CN (mtls, default) or user name")
    p.add_argument("--dispatchers", type=_names, default=["dispatcher-1"], metavar="A,B",
                   help="dispatcher identities (default dispatcher-1)")
    p.add_argument("--operators", type=_names, default=["operator"], metavar="A,B",
                   help="operator identities (default operator)")
    p.add_argument("--dashboards", type=_names, default=["dashboard"], metavar="A,B",
                   help="dashboard (read-only) identities (default dashboard)")
    p.add_argument("--fleet-sims", type=_names, default=["fleet-sim"], metavar="A,B",
                   help="simulation identities: every truck's rights and an operator's "
                        "(default fleet-sim; '' for none)")
    p.add_argument("--certs", default=CERTS, metavar="DIR",
                   help="where the router's certificate files are (mtls; default %(default)s)")
    p.add_argument("--users", default=USERS, metavar="FILE",
                   help="the user:password dictionary file (usrpwd; default %(default)s)")
    p.add_argument("--out", metavar="FILE", help="write here (default: stdout)")
    p.add_argument("--names", metavar="FILE",
                   help="also write every identity, one per line (the certificates to issue)")
    add_verbose(p)
    p.set_defaults(handler=_cmd_acl)


def router_config_text(args: argparse.Namespace) -> tuple[str, list[str]]:
    """The router config's text for ``args``, and every identity in it."""
    from dispatcher.acl import identities, router_file
    from dispatcher.protocol import Keys
    from dispatcher.site import load_site

    site = load_site(args.site)
    who = identities([t.truck_id for t in site.fleet], dispatchers=args.dispatchers,
                     operators=args.operators, dashboards=args.dashboards,
                     fleet_sims=args.fleet_sims)
    config = router_file(Keys(args.prefix, site.name), who, args.auth, certs=args.certs,
                         users=args.users)
    head = (f"// The Zenoh router of site {site.name!r}: made by `pitdispatch acl --site "
            f"{args.site} --auth {args.auth}`; run it again after changing the fleet.\n"
            f"// Deny by default: each role may do only what its rules grant "
            f"(dispatcher/acl.py). {len(who.all())} identities.\n")
    body = json.dumps(config, indent=2)
    return head + body + "\n", who.all()


def _cmd_acl(args: argparse.Namespace) -> int:
    try:
        text, names = router_config_text(args)
        if args.out:
            Path(args.out).write_text(text)
        else:
            out(text.rstrip("\n"))
        if args.names:
            Path(args.names).write_text("\n".join(names) + "\n")
    except ValueError as exc:
        return fail(*error_of(exc))
    except OSError as exc:
        return fail(ErrorCode.BAD_REQUEST, f"cannot write: {exc}")
    if args.out:
        note(f"wrote {args.out}: {len(names)} identities")
    return 0
