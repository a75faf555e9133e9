"""The Zenoh router's access control for a site, made from the site: deny by default.

:func:`access_control` returns the ``access_control`` section of a Zenoh router
config (``pitdispatch acl --site FILE`` writes it, with the router's TLS or
password section around it). Nothing is allowed unless a rule grants it, and
every rule names the site's own keys (``{prefix}/{site}/...``), so a client
of another site, or one not listed, can do nothing at all.

Roles (each a subject, by certificate CN with mTLS or by user name with
user/password authentication):

- **dispatcher** (``dispatchers``, default ``dispatcher-1``): everything under the
  site's keys, both ways;
- **truck** (one subject per truck of the site's fleet, named by its truck id):
  publish its own ``state`` and ``trip``, declare its own liveliness token,
  subscribe to and receive its own ``route`` and ``clearance``, and ask for
  routes (``get plan``, read only). Nothing of any other truck: a truck speaks
  only for itself;
- **operator**: put haul tasks and terrain updates; ask for statuses, cancels,
  lists, routes and the terrain history; follow statuses, refusals, edit
  outcomes and who is alive;
- **dashboard**: read only: subscribe to everything of the site, ask the read
  queries (routes, statuses, lists, history), watch liveliness; no put, no
  queryable, no token. A recorder (``pitdispatch record``) is a dashboard;
- **fleet-sim**: the simulation runs the trucks and their mine control in one
  process, so it holds every truck's rights and the operator's.

What a role may do is :data:`ROLE_RULES`: (messages, flows, key templates)
per rule, ``{root}`` the site's key root and ``{truck}`` the subject's truck.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from dispatcher.protocol import Keys, check_id

__all__ = ["DEFAULT_DISPATCHERS", "ROLE_RULES", "Identities", "access_control", "identities",
           "mtls_client", "router_file"]

Auth = Literal["mtls", "usrpwd"]
DEFAULT_DISPATCHERS = ("dispatcher-1",)

_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
        "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_READ_QUERIES = ["{root}/plan", "{root}/tasks/*/status", "{root}/query/**",
                 "{root}/terrain/history"]
_ALIVE = ["{root}/alive/**"]

Rule = tuple[list[str], list[str], list[str]]  # messages, flows, key templates

ROLE_RULES: dict[str, dict[str, Rule]] = {
    "dispatcher": {
        "all": (_ALL, ["ingress", "egress"], ["{root}/**"]),
    },
    "truck": {
        "reports": (["put"], ["ingress"], ["{root}/trucks/{truck}/state",
                                           "{root}/trucks/{truck}/trip"]),
        "presence": (["liveliness_token"], ["ingress"], ["{root}/alive/trucks/{truck}"]),
        "orders": (["declare_subscriber"], ["ingress"], ["{root}/trucks/{truck}/route",
                                                         "{root}/trucks/{truck}/clearance"]),
        "orders_in": (["put"], ["egress"], ["{root}/trucks/{truck}/route",
                                            "{root}/trucks/{truck}/clearance"]),
        "ask_route": (["query"], ["ingress"], ["{root}/plan"]),
        "route_answer": (["reply"], ["egress"], ["{root}/plan"]),
    },
    "operator": {
        "inputs": (["put"], ["ingress"], ["{root}/tasks/*", "{root}/terrain/updates"]),
        "ask": (["query"], ["ingress"], [*_READ_QUERIES, "{root}/tasks/*/cancel"]),
        "answers": (["reply"], ["egress"], [*_READ_QUERIES, "{root}/tasks/*/cancel"]),
        "follow": (["declare_subscriber"], ["ingress"], [
            "{root}/tasks/*/status", "{root}/tasks/*/refused", "{root}/terrain/applied/*"]),
        "followed": (["put"], ["egress"], [
            "{root}/tasks/*/status", "{root}/tasks/*/refused", "{root}/terrain/applied/*"]),
        "watch": (["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], _ALIVE),
        "watched": (["liveliness_token", "reply"], ["egress"], _ALIVE),
    },
    "dashboard": {
        "listen": (["declare_subscriber"], ["ingress"], ["{root}/**"]),
        "heard": (["put", "delete"], ["egress"], ["{root}/**"]),
        "ask": (["query"], ["ingress"], _READ_QUERIES),
        "answers": (["reply"], ["egress"], _READ_QUERIES),
        "watch": (["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], _ALIVE),
        "watched": (["liveliness_token", "reply"], ["egress"], _ALIVE),
    },
}
"""What each role may do; everything else is denied."""


@dataclass(frozen=True)
class Identities:
    """Who is who on a site's bus: the names (certificate CNs or user names) of each role."""

    dispatchers: tuple[str, ...]
    trucks: tuple[str, ...]
    operators: tuple[str, ...]
    dashboards: tuple[str, ...]
    fleet_sims: tuple[str, ...]

    def all(self) -> list[str]:
        """Every name, once, in role order (the certificates to issue)."""
        names = [*self.dispatchers, *self.trucks, *self.operators, *self.dashboards,
                 *self.fleet_sims]
        return list(dict.fromkeys(names))


def identities(trucks: Sequence[str], *, dispatchers: Sequence[str] = DEFAULT_DISPATCHERS,
               operators: Sequence[str] = ("operator",),
               dashboards: Sequence[str] = ("dashboard",),
               fleet_sims: Sequence[str] = ("fleet-sim",)) -> Identities:
    """The identities of a site (each name checked as an id; one role per name)."""
    groups = {"dispatchers": dispatchers, "trucks": trucks, "operators": operators,
              "dashboards": dashboards, "fleet_sims": fleet_sims}
    seen: dict[str, str] = {}
    for role, names in groups.items():
        for name in names:
            check_id(name, role[:-1])
            if name in seen:
                raise ValueError(f"{name!r} is in both {seen[name]} and {role}: one role a name")
            seen[name] = role
    return Identities(**{k: tuple(v) for k, v in groups.items()})


def access_control(keys: Keys, who: Identities, auth: Auth = "mtls") -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, the roles' rules granted.

    ``auth`` says how subjects are named: ``mtls`` by certificate common name,
    ``usrpwd`` by user name.

    >>> acl = access_control(Keys("mine", "demo"), identities(["truck-1"]))
    >>> acl["default_permission"], [s["id"] for s in acl["subjects"]]
    ('deny', ['dispatchers', 'truck-1', 'operators', 'dashboards', 'fleet-sims'])
    >>> sorted(k for r in acl["rules"] if r["id"] == "truck-1.reports" for k in r["key_exprs"])
    ['mine/demo/trucks/truck-1/state', 'mine/demo/trucks/truck-1/trip']
    """
    by = "cert_common_names" if auth == "mtls" else "usernames"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def grant(subject: str, names: Sequence[str], roles: Sequence[tuple[str, str | None]]
              ) -> None:
        if not names:
            return
        ids = []
        for role, truck in roles:
            for rule_id, (messages, flows, templates) in ROLE_RULES[role].items():
                rid = f"{truck or role}.{rule_id}"
                if any(r["id"] == rid for r in rules):
                    ids.append(rid)
                    continue
                rules.append({"id": rid, "permission": "allow", "messages": list(messages),
                              "flows": list(flows),
                              "key_exprs": [t.format(root=keys.root, truck=truck)
                                            for t in templates]})
                ids.append(rid)
        subjects.append({"id": subject, by: list(names)})
        policies.append({"id": f"{subject}-may", "rules": list(dict.fromkeys(ids)),
                         "subjects": [subject]})

    grant("dispatchers", who.dispatchers, [("dispatcher", None)])
    for truck in who.trucks:
        grant(truck, [truck], [("truck", truck)])
    grant("operators", who.operators, [("operator", None)])
    grant("dashboards", who.dashboards, [("dashboard", None)])
    grant("fleet-sims", who.fleet_sims,
          [("operator", None), *(("truck", t) for t in who.trucks)])
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_file(keys: Keys, who: Identities, auth: Auth, *, certs: str = "/etc/pitdispatch/certs",
                users: str = "/etc/pitdispatch/zenoh/users.txt") -> dict[str, Any]:
    """A router config file's content: TLS with client certificates in ``certs`` (``mtls``)
    or the user:password dictionary ``users`` (``usrpwd``), and the access control.

    The mode, endpoints and scouting are pitdispatch's own (set from its options).
    """
    if auth == "mtls":
        transport: dict[str, Any] = {"link": {"tls": {
            "listen_certificate": f"{certs}/router.pem",
            "listen_private_key": f"{certs}/router.key",
            "enable_mtls": True, "root_ca_certificate": f"{certs}/ca.pem"}}}
    else:
        transport = {"auth": {"usrpwd": {"dictionary_file": users}}}
    return {"transport": transport, "access_control": access_control(keys, who, auth)}


def mtls_client(certs: str, name: str) -> dict[str, Any]:
    """A client config file's content for identity ``name`` (its pair in ``certs``)."""
    return {"transport": {"link": {"tls": {
        "root_ca_certificate": f"{certs}/ca.pem", "enable_mtls": True,
        "connect_certificate": f"{certs}/{name}.pem",
        "connect_private_key": f"{certs}/{name}.key"}}}}
