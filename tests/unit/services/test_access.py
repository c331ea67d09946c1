"""The router's access control block, as generated from a site's cameras."""

from __future__ import annotations

from vtwin.services.access import access_control, service_users


def _granted(block: dict, user: str) -> list[dict]:
    """The rules a client logged in as ``user`` gets (its own policy and everyone's)."""
    subjects = {
        s["id"] for s in block["subjects"] if "usernames" not in s or user in s["usernames"]
    }
    ids = {r for p in block["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    return [r for r in block["rules"] if r["id"] in ids]


def _may(block: dict, user: str, message: str, flow: str, key: str) -> bool:
    return any(
        message in r["messages"] and flow in r["flows"] and key in r["key_exprs"]
        for r in _granted(block, user)
    )


def test_the_block_is_deny_by_default_and_well_formed() -> None:
    block = access_control("main", ["cam1", "cam2"])
    assert block["enabled"] and block["default_permission"] == "deny"
    ids = [r["id"] for r in block["rules"]]
    assert len(ids) == len(set(ids))
    assert {r for p in block["policies"] for r in p["rules"]} <= set(ids)
    known = {s["id"] for s in block["subjects"]}
    assert {s for p in block["policies"] for s in p["subjects"]} <= known
    users = {u for s in block["subjects"] for u in s.get("usernames", [])}
    assert users == set(service_users(["cam1", "cam2"]))
    assert all(r["permission"] == "allow" for r in block["rules"])


def test_only_each_service_may_publish_its_own_messages() -> None:
    b = access_control("main", ["cam1", "cam2"])
    dets, tracks = "vtwin/main/cam/cam1/detections", "vtwin/main/tracks"
    col = "vtwin/main/zone/*/collision"
    assert _may(b, "detector-cam1", "put", "ingress", dets)
    assert not _may(b, "detector-cam2", "put", "ingress", dets)
    assert _may(b, "detector", "put", "ingress", dets)  # a replica that claims any camera
    for user in ("detector-cam1", "detector", "collision", "logger", "viewer"):
        assert not _may(b, user, "put", "ingress", tracks), user
    assert _may(b, "tracker", "put", "ingress", tracks)
    for user in ("detector-cam1", "tracker", "logger", "signals", "viewer"):
        assert not _may(b, user, "put", "ingress", col), user
    assert _may(b, "collision", "put", "ingress", col)
    # Anyone reads collision messages and status, and asks the logger, unless it is private.
    assert _may(b, "viewer", "declare_subscriber", "ingress", "vtwin/**/collision")
    assert _may(b, "viewer", "query", "ingress", "vtwin/main/log/collision")
    private = access_control("main", ["cam1"], public_history=False)
    assert not _may(private, "viewer", "query", "ingress", "vtwin/main/log/collision")
    # Anyone sees which services are up; nobody but a detector holds a detector's
    # liveliness token (a camera shown up).
    assert _may(b, "viewer", "liveliness_query", "ingress", "vtwin/main/alive/**")
    assert not _may(b, "viewer", "liveliness_token", "ingress", "vtwin/main/alive/detector/cam1/*")
