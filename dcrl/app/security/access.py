"""Who the clients of a secured run are and what each may do: the roles, their names, their grants, and the
router's access control made from the grants."""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from dcrl.core.errors import ConfigError
from dcrl.protocol.keys import Keys, Service


class Role(enum.StrEnum):
    """Who a client of a secured run is: each role has its own certificate, password, config and permissions."""

    LEARNER = "learner"
    CURRICULUM = "curriculum"
    ACTOR = "actor"
    OPERATOR = "operator"
    MONITOR = "monitor"


ROUTER = "router"
"""The router's certificate and config files are named after it (router.pem, router.key, router.json5)."""
_COMMON_NAME_LIMIT = 64  # RFC 5280's upper bound of a common name


def common_name(run: str, role: str) -> str:
    """The common name of `role`'s certificate in run `run`: the subject the router's access control knows it by."""
    name = f"dcrl/{run}/{role}"
    if len(name) > _COMMON_NAME_LIMIT:
        longest = _COMMON_NAME_LIMIT - len(f"dcrl//{Role.CURRICULUM}")
        raise ConfigError(
            f"run name {run!r} is too long for a certificate's common name ({name!r} has {len(name)} characters, "
            f"at most {_COMMON_NAME_LIMIT}); a secured run's name has at most {longest} characters"
        )
    return name


def user_name(role: Role) -> str:
    """The user name of `role` in the router's password dictionary."""
    return role.value


# --- what each role may do ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grants:
    """What one role does on the network, as key expressions; its access-control rules are derived from these."""

    publish: tuple[str, ...] = ()
    """Keys it puts on."""
    subscribe: tuple[str, ...] = ()
    """Key expressions it declares subscribers on (and so receives puts on)."""
    serve: tuple[str, ...] = ()
    """Keys of its queryables (it declares them and replies on them)."""
    query: tuple[str, ...] = ()
    """Selectors it sends queries on (and so receives replies on)."""
    tokens: tuple[str, ...] = ()
    """Liveliness tokens it declares."""
    watch: tuple[str, ...] = ()
    """Liveliness key expressions it subscribes to or queries."""


def role_grants(keys: Keys, role: Role) -> Grants:
    """The grants of `role` in the run of `keys`: exactly what the key table of protocol/keys.py gives it."""
    root = keys.root

    def own(service: Service) -> tuple[str, str]:
        """Every service publishes its own status and metrics (any instance)."""
        return f"{root}/status/{service}/*", f"{root}/metrics/{service}/*"

    def presence(service: Service) -> str:
        return f"{root}/presence/{service}/*"

    if role is Role.LEARNER:
        return Grants(
            publish=(keys.policy, keys.credits, keys.test_results, keys.stop, *own(Service.LEARNER)),
            subscribe=(keys.all_episodes, keys.curriculum, keys.stop),
            serve=(keys.latest_policy,),
            query=(keys.latest_curriculum,),
            tokens=(presence(Service.LEARNER),),
            watch=(presence(Service.CURRICULUM),),  # a departed curriculum's goals are no longer augmented with
        )
    if role is Role.CURRICULUM:
        return Grants(
            publish=(keys.curriculum, *own(Service.CURRICULUM)),
            subscribe=(keys.all_episodes, keys.test_results, keys.stop),
            serve=(keys.latest_curriculum,),
            tokens=(presence(Service.CURRICULUM),),
        )
    if role is Role.ACTOR:
        return Grants(
            publish=(f"{root}/episodes/*", *own(Service.ACTOR)),
            subscribe=(keys.policy, keys.curriculum, keys.credits, keys.stop),
            query=(keys.latest_query,),
            tokens=(presence(Service.ACTOR),),
            # A departed curriculum's goals are no longer pursued; the live learner's incarnation is followed.
            watch=(presence(Service.CURRICULUM), presence(Service.LEARNER)),
        )
    if role is Role.OPERATOR:
        return Grants(
            publish=(keys.stop, *own(Service.LAUNCHER)),
            subscribe=(keys.all_status, keys.all_metrics, keys.stop),
            tokens=(presence(Service.LAUNCHER),),
            watch=(keys.all_presence,),
        )
    if role is Role.MONITOR:
        return Grants(subscribe=(keys.all_status, keys.all_metrics))
    raise ConfigError(f"unknown role {role!r}; allowed: {', '.join(Role)}")


# --- the router's access control ------------------------------------------------------------------------------------


def _unique(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _intersecting(ours: Sequence[str], theirs: Iterable[str]) -> list[str]:
    """Those of `theirs` that intersect one of `ours` (zenoh's own key-expression matching)."""
    mine = [zenoh.KeyExpr(key) for key in ours]
    return _unique(key for key in theirs if any(zenoh.KeyExpr(key).intersects(own) for own in mine))


def role_rules(role: Role, grants: Mapping[Role, Grants]) -> list[dict[str, Any]]:
    """The access-control rules of `role`, given every role's grants.

    Ingress (what the router accepts from the role) is the role's own grants. Egress (what the router forwards to
    it) is what it subscribed to, replies to its queries, the queries of others that reach its queryables, the
    liveliness it watches, and the declarations of others' subscribers and queryables that match what it publishes
    or queries (declarations carry no data; a client learns from them that someone listens).
    """
    mine = grants[role]
    others = [g for r, g in grants.items() if r is not role]
    ingress = {
        "put": list(mine.publish),
        "declare_subscriber": list(mine.subscribe),
        "declare_queryable": list(mine.serve),
        "reply": list(mine.serve),
        "query": list(mine.query),
        "liveliness_token": list(mine.tokens),
        "declare_liveliness_subscriber": list(mine.watch),
        "liveliness_query": list(mine.watch),
    }
    egress = {
        "put": list(mine.subscribe),
        "reply": list(mine.query),
        "query": _intersecting(mine.serve, (q for g in others for q in g.query)),
        "liveliness_token": list(mine.watch),
        "declare_subscriber": _intersecting(mine.publish, (s for g in others for s in g.subscribe)),
        "declare_queryable": _intersecting(mine.query, (s for g in others for s in g.serve)),
    }
    rules = []
    for flow, messages in (("ingress", ingress), ("egress", egress)):
        for message, key_exprs in messages.items():
            if key_exprs:
                rules.append(
                    {
                        "id": f"{role}-{flow}-{message}",
                        "permission": "allow",
                        "flows": [flow],
                        "messages": [message],
                        "key_exprs": _unique(key_exprs),
                    }
                )
    return rules


def access_control(keys: Keys, roles: Iterable[Role] = tuple(Role)) -> dict[str, Any]:
    """The router's `access_control` section: deny by default, each role allowed what its grants say.

    A role's subject needs both its certificate's common name and its user name: a stolen key without the password,
    or the password without the key, matches no subject and so may do nothing.
    """
    chosen = list(dict.fromkeys(roles))
    grants = {role: role_grants(keys, role) for role in chosen}
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in chosen:
        role_rule_list = role_rules(role, grants)
        rules.extend(role_rule_list)
        subjects.append(
            {"id": role.value, "cert_common_names": [common_name(keys.run, role)], "usernames": [user_name(role)]}
        )
        policies.append({"id": role.value, "rules": [rule["id"] for rule in role_rule_list], "subjects": [role.value]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
