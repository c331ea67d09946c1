"""Who may publish what: the router's Zenoh access control for one site, from its site file.

Every service connects with its own user name (Zenoh user/password authentication,
``VTWIN_ZENOH_USER`` and ``VTWIN_ZENOH_PASSWORD_FILE``; the router's ``users`` file has one
``name:password`` line each):

========================  =====================================================================
user                      may
========================  =====================================================================
``detector-<camera>``     publish that camera's detections and status, hold its liveliness token
``detector``              the same for any camera of the site (replicas that claim a camera
                          with ``--camera auto``, as compose's ``--scale detector=N``)
``tracker``               read every camera's detections; publish tracks and the site's status
``collision``             read tracks and signals; publish collision messages (and answer the
                          logger's history queries to its publication caches)
``logger``                read every collision message; answer ``vtwin/<site>/log/collision``
``signals``               publish the site's signal states
anyone else (a viewer)    read collision messages, status and who is up; query the history
                          (unless the site's history is private)
========================  =====================================================================

Everything else is refused by the router (``default_permission: deny``): a detector's
credentials cannot publish tracks or collision messages, or another camera's detections, and a
viewer can publish nothing. Zenoh matches a declaration's key expression by *inclusion* in a
rule's, and ``**`` does not cross a ``@`` chunk: the advanced publisher and subscriber's
``<key>/@adv/...`` keys (caches, heartbeats, liveliness) have rules of their own.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["access_control", "service_users"]

PUB = ["put", "delete"]
SUB = ["declare_subscriber"]
TOKEN = ["liveliness_token"]
WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def service_users(cameras: Sequence[str]) -> list[str]:
    """The user names the access control knows, one per service (a detector per camera)."""
    return [
        *(f"detector-{c}" for c in cameras),
        "detector",
        "tracker",
        "collision",
        "logger",
        "signals",
    ]


def access_control(
    site: str, cameras: Sequence[str], public_history: bool = True
) -> dict[str, Any]:
    """The ``access_control`` block of a router's Zenoh configuration for ``site``."""
    s = f"vtwin/{site}"
    collision = [f"{s}/zone/*/collision"]
    adv = [f"{s}/zone/*/collision/@adv/**"]
    every_collision = ["vtwin/**/collision"]
    every_adv = ["vtwin/**/collision/@adv/**"]
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]  # no property: every client

    def rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> str:
        rules.append(
            {"id": rid, "permission": "allow", "flows": [flow], "messages": messages,
             "key_exprs": keys}
        )  # fmt: skip
        return rid

    def role(user: str, granted: list[str]) -> None:
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "subjects": [user], "rules": granted})

    def reads(rid: str, keys: list[str]) -> list[str]:
        """Subscribe to ``keys`` and be sent what is published there."""
        return [rule(f"{rid}-sub", "ingress", SUB, keys), rule(f"{rid}-in", "egress", PUB, keys)]

    def writes(rid: str, keys: list[str]) -> list[str]:
        """Publish on ``keys``."""
        return [rule(f"{rid}-pub", "ingress", PUB, keys)]

    def asks(rid: str, keys: list[str]) -> list[str]:
        """Query ``keys`` and be sent the replies."""
        return [
            rule(f"{rid}-query", "ingress", ["query"], keys),
            rule(f"{rid}-reply", "egress", ["reply"], keys),
        ]

    def answers(rid: str, keys: list[str]) -> list[str]:
        """A queryable on ``keys``: queries sent to it, its replies taken."""
        return [
            rule(f"{rid}-serve", "ingress", ["declare_queryable", "reply"], keys),
            rule(f"{rid}-asked", "egress", ["query"], keys),
        ]

    def follows(rid: str, keys: list[str]) -> list[str]:
        """See the liveliness tokens on ``keys`` (subscriber with history)."""
        return [
            rule(f"{rid}-watch", "ingress", WATCH, keys),
            rule(f"{rid}-seen", "egress", ["liveliness_token", "reply"], keys),
        ]

    def alive(rid: str, keys: list[str]) -> list[str]:
        """Hold liveliness tokens on ``keys``."""
        return [rule(f"{rid}-token", "ingress", TOKEN, keys)]

    # An advanced subscriber (the logger, a viewer's) on collision messages: history from the
    # publishers' caches, heartbeats, publisher detection, its own liveliness.
    def advanced_subscriber(rid: str) -> list[str]:
        return [
            *reads(f"{rid}-collision", every_collision),
            *reads(f"{rid}-adv", every_adv),
            *follows(f"{rid}-adv-pubs", every_adv),
            *asks(f"{rid}-adv", every_adv),
            *alive(f"{rid}-adv", every_adv),
        ]

    viewer = [
        # Every client hears where subscribers, queryables and liveliness subscribers are
        # (whatever key they declare): a publisher sends nothing where it knows of none.
        rule(
            "anyone-learns-declarations",
            "egress",
            ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"],
            ["**", *every_adv],
        ),  # fmt: skip
        *advanced_subscriber("viewer"),
        *reads("viewer-status", [f"{s}/status", f"{s}/status/**"]),
        *follows("viewer-alive", [f"{s}/alive/**"]),  # which services are up
    ]
    if public_history:
        viewer += asks("viewer-history", [f"{s}/log/collision"])
    policies.append({"id": "anyone", "subjects": ["anyone"], "rules": viewer})

    for cam in [*cameras, None]:  # None: the user for any camera of the site
        d = "detector" if cam is None else f"detector-{cam}"
        cams = list(cameras) if cam is None else [cam]
        own = [f"{s}/cam/{c}/detections" for c in cams] + [f"{s}/status/detector/{c}" for c in cams]
        role(d, [
            *writes(d, own),
            *alive(d, [f"{s}/alive/detector/{c}/*" for c in cams]),
            # `--camera auto` sees which cameras other detectors hold.
            *follows(f"{d}-claims", [f"{s}/alive/detector/**"]),
        ])  # fmt: skip
    role("tracker", [
        *reads("tracker-detections", [f"{s}/cam/*/detections"]),
        *follows("tracker-detectors", [f"{s}/alive/detector/**"]),
        *writes("tracker", [f"{s}/tracks", f"{s}/status"]),
        *alive("tracker", [f"{s}/alive/tracker/*"]),
    ])  # fmt: skip
    role("collision", [
        *reads("collision-tracks", [f"{s}/tracks", f"{s}/signal/*"]),
        *follows("collision-trackers", [f"{s}/alive/tracker/**"]),
        *writes("collision", [*collision, *adv, f"{s}/status/collision/*"]),
        *alive("collision", [f"{s}/alive/collision/*", *adv]),
        # Its publication caches answer the logger's (and viewers') history queries.
        *answers("collision-cache", adv),
        *reads("collision-adv", adv),  # subscribers' liveliness and heartbeats
        *follows("collision-adv-subs", adv),
    ])  # fmt: skip
    role("logger", [
        *advanced_subscriber("logger"),
        # It answers for every site it stores (its queryable is on vtwin/*/log/collision).
        *answers("logger-history", ["vtwin/*/log/collision"]),
        *writes("logger", [f"{s}/status/logger/*"]),
        *alive("logger", [f"{s}/alive/logger/*"]),
    ])  # fmt: skip
    role("signals", writes("signals", [f"{s}/signal/*"]))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
