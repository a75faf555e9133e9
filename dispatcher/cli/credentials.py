"""``pitdispatch credentials user|token``: entries for the HTTP API's credentials file.

``user NAME --role R`` reads a password from stdin (a terminal prompts twice,
without echo) and prints a ``[[users]]`` entry holding its scrypt hash;
``token NAME --role R`` makes a random token, prints the token once on
stderr and the ``[[tokens]]`` entry (its SHA-256) on stdout. Append the
entry to the file ``dashboard --credentials FILE`` reads
(:mod:`dispatcher.credentials`); neither secret is stored.
"""

from __future__ import annotations

import argparse
import getpass
import sys

from dispatcher.cli.args import Subparsers, add_verbose
from dispatcher.cli.output import out
from dispatcher.credentials import ROLES, new_token, password_entry

__all__ = ["add"]


def add(subparsers: Subparsers) -> None:
    """Add the ``credentials`` subcommand."""
    p = subparsers.add_parser("credentials", help="make entries of the HTTP API's "
                                                  "credentials file (users, tokens)")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    for name, text in (("user", "a person who logs in with a password (read from stdin)"),
                       ("token", "a system that sends a bearer token (made up, printed once)")):
        a = actions.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        a.add_argument("name", metavar="NAME")
        a.add_argument("--role", choices=ROLES, required=True,
                       help="viewer (reads) or operator (reads and acts)")
        add_verbose(a)
        a.set_defaults(handler=_cmd_credentials_user if name == "user"
                       else _cmd_credentials_token)


def _cmd_credentials_user(args: argparse.Namespace) -> int:
    from dispatcher.cli.output import error_of, fail

    try:
        if sys.stdin.isatty():
            password = getpass.getpass(f"password for {args.name}: ")
            if getpass.getpass("again: ") != password:
                raise ValueError("the two passwords differ")
        else:
            password = sys.stdin.readline().rstrip("\r\n")
        out(password_entry(args.name, args.role, password).rstrip("\n"))
    except ValueError as exc:
        return fail(*error_of(exc))
    return 0


def _cmd_credentials_token(args: argparse.Namespace) -> int:
    from dispatcher.cli.output import error_of, fail

    try:
        token, entry = new_token(args.name, args.role)
    except ValueError as exc:
        return fail(*error_of(exc))
    print(f"token for {args.name} (shown once; give it to that system): {token}",
          file=sys.stderr, flush=True)
    out(entry.rstrip("\n"))
    return 0
