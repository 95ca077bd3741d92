"""The link's key expressions (robot_runtime/transport/keys.py, docs/protocol.md)."""

from __future__ import annotations

import dataclasses

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from robot_runtime.errors import ConfigError
from robot_runtime.transport.keys import (
    ANY_BODY_PRESENCE,
    ROLES,
    SERVICES,
    Keys,
    check_prefix,
    default_prefix,
    prefix_of_presence,
)

chunks = st.text(
    alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.",
    min_size=1,
    max_size=12,
)
prefixes = st.lists(chunks, min_size=1, max_size=5).map("/".join)


@pytest.mark.parametrize(
    "prefix",
    ["robots/small14", "a", "lab-2/robot_1/v1.2", "A/B/C/D/E/F", "site/presence/r1", "0", "."],
)
def test_check_prefix_accepts_plain_chunks(prefix: str) -> None:
    assert check_prefix(prefix) == prefix
    zenoh.KeyExpr(prefix)  # zenoh agrees


@pytest.mark.parametrize(
    "prefix",
    [
        "",
        "*",
        "**",
        "robots/*",
        "robots/**",
        "robots/*/x",
        "robots/sm*ll",
        "/robots/a",
        "robots/a/",
        "/",
        "robots//a",
        "robots/a$b",
        "robots/$*",
        "robots/a#b",
        "robots/a?b",
        "robots/a b",
        "robots/a\tb",
        "robots/a\n",
        "robots/é",
        "robots/a@b",
        "@/a",
    ],
)
def test_check_prefix_rejects(prefix: str) -> None:
    with pytest.raises(ConfigError) as err:
        check_prefix(prefix, "configs/zenoh.toml")
    assert (err.value.path, err.value.key, err.value.value) == (
        "configs/zenoh.toml",
        "prefix",
        prefix,
    )
    assert repr(prefix) in str(err.value) or prefix == ""
    with pytest.raises(ConfigError):
        Keys(prefix)


def test_check_prefix_error_names_the_chunk_and_the_source() -> None:
    with pytest.raises(ConfigError, match=r"chunk '\*'") as err:
        check_prefix("robots/*/x")
    assert err.value.path == "<command line>"
    with pytest.raises(ConfigError, match="empty"):
        check_prefix("")


@given(prefixes)
def test_every_plain_prefix_is_accepted(prefix: str) -> None:
    assert check_prefix(prefix) == prefix


@given(prefixes, st.sampled_from(["*", "$", "#", "?", " ", "/", "//"]), st.data())
def test_a_bad_character_anywhere_is_rejected(prefix: str, bad: str, data: st.DataObject) -> None:
    at = data.draw(st.integers(0, len(prefix)))
    broken = prefix[:at] + bad + prefix[at:]
    if bad == "/" and 0 < at < len(prefix) and "/" not in (prefix[at - 1], prefix[at]):
        return  # a "/" between two characters of a chunk just splits it
    with pytest.raises(ConfigError):
        check_prefix(broken)


def test_keys_of_a_robot() -> None:
    k = Keys.for_robot("small14")
    assert k.prefix == default_prefix("small14") == "robots/small14"
    assert k.state == "robots/small14/state"
    assert k.command == "robots/small14/cmd"
    assert k.telemetry == "robots/small14/telemetry"
    assert k.health_all == "robots/small14/health/*"
    assert k.presence_all == "robots/small14/presence/*"
    assert k.services_all == "robots/small14/svc/*"
    assert [k.health(r) for r in ROLES] == [f"robots/small14/health/{r}" for r in ROLES]
    assert [k.presence(r) for r in ROLES] == [f"robots/small14/presence/{r}" for r in ROLES]
    assert [k.service(s) for s in SERVICES] == [f"robots/small14/svc/{s}" for s in SERVICES]
    assert Keys.for_robot("small14", prefix="lab/r1").state == "lab/r1/state"
    assert ROLES == ("body", "brain", "dashboard")
    assert SERVICES == ("enable", "disable", "estop", "clear_estop", "tare", "status", "reset")
    assert k.info("brain") == "robots/small14/info/brain"


def test_keys_are_frozen_and_checked() -> None:
    k = Keys("lab/r1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        k.prefix = "lab/*"  # type: ignore[misc]
    with pytest.raises(ConfigError):
        Keys.for_robot("small 14")
    with pytest.raises(ConfigError):
        Keys.for_robot("small14", prefix="lab/")


def test_unknown_role_or_service_is_refused() -> None:
    k = Keys("lab/r1")
    for bad in ("", "*", "Body", "operator"):
        with pytest.raises(ValueError, match="unknown role"):
            k.health(bad)
        with pytest.raises(ValueError, match="unknown role"):
            k.presence(bad)
    for bad in ("", "*", "reboot", "Enable"):
        with pytest.raises(ValueError, match="unknown service"):
            k.service(bad)


@given(prefixes)
def test_keys_are_zenoh_key_expressions_and_wildcards_cover_them(prefix: str) -> None:
    k = Keys(prefix)
    ke = zenoh.KeyExpr
    for key in (k.state, k.command, k.telemetry):
        assert str(ke(key)) == key
    for role in ROLES:
        assert ke(k.health_all).includes(ke(k.health(role)))
        assert ke(k.presence_all).includes(ke(k.presence(role)))
        assert not ke(k.presence_all).includes(ke(k.health(role)))
    for name in SERVICES:
        assert ke(k.services_all).includes(ke(k.service(name)))
    assert ke(ANY_BODY_PRESENCE).includes(ke(k.presence("body")))
    assert not ke(ANY_BODY_PRESENCE).includes(ke(k.presence("brain")))
    # the high-rate keys are distinct, and none falls under another robot's wildcards
    assert len({k.state, k.command, k.telemetry}) == 3
    other = Keys(prefix + "x")
    assert not ke(other.presence_all).includes(ke(k.presence("body")))


@given(prefixes, st.sampled_from(ROLES))
def test_prefix_of_presence_inverts_presence(prefix: str, role: str) -> None:
    assert prefix_of_presence(Keys(prefix).presence(role)) == prefix


def test_prefix_of_presence_edge_cases() -> None:
    # a prefix with a chunk named "presence": the last "/presence/" is the token's
    assert prefix_of_presence("site/presence/r1/presence/body") == "site/presence/r1"
    assert prefix_of_presence("robots/a/presence/brain") == "robots/a"
    # not a presence key: returned unchanged
    assert prefix_of_presence("robots/a/state") == "robots/a/state"
    assert prefix_of_presence("presence/body") == "presence/body"
