"""The closed bus: Zenoh over mutual TLS, with access control keyed on certificate common names.

One function writes the router's whole security configuration, so the router that ``telepick
router --secure`` / ``telepick up --secure`` runs and the ``eclipse/zenoh`` container's
``deploy/zenoh/router.json5`` cannot drift apart (a test compares them):

- **TLS only, client certificates required.** The router listens on ``tls/`` endpoints only
  (``transport/link/protocols``) with ``enable_mtls``: a client without a certificate signed by
  the bus's CA fails the handshake and never gets a session.
- **Default deny.** A session whose certificate is valid but whose common name is not one of
  :data:`~telepick.certs.SERVICE_NAMES` (or ``router``) may do nothing at all.
- **Every service** may publish, subscribe, query, serve and use liveliness under ``telepick/**``,
  except that:

  - only ``planner`` and ``ui`` may query ``telepick/*/robot/execute`` or put on
    ``telepick/*/robot/stop`` (and on ``robot/gripper``, which moves the gripper);
  - only ``robot`` may put on ``telepick/*/robot/state`` (and ``telepick/*/sim/world``, the twin it
    owns) or serve queries under ``telepick/*/robot/**``, so nobody can pose as the robot.

  These are *deny* rules, and Zenoh checks deny before allow: no key expression widened with
  ``*`` or ``**`` gets round them (the tests try).
- **Router to router** (two hosts): the other router's certificate (common name ``router``) may
  forward anything under ``telepick/**``; each router enforces the rules for its own clients.

A client (a service, ``telepick record``/``replay``) joins with :func:`client_tls` from its own
certificate: :class:`~telepick.config.BusSettings` ``tls`` does that for every session.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from . import keys
from .certs import ROUTER_NAME, SERVICE_NAMES, CertPaths, cert_paths
from .errors import ConfigError

__all__ = [
    "ALL_MESSAGES",
    "COMMANDERS",
    "CONTAINER_CERTS",
    "DEFAULT_SECURE_ENDPOINT",
    "ROBOT_COMMAND_KEYS",
    "ROBOT_OUTPUT_KEYS",
    "OBSERVE_MESSAGES",
    "OWNER_MESSAGES",
    "ROBOT_COMMAND_PUT_KEYS",
    "access_control",
    "check_secure_endpoints",
    "client_tls",
    "render_router_json5",
    "router_tls",
    "own_keys",
    "secure_router_config",
    "service_cert_paths",
]

DEFAULT_SECURE_ENDPOINT = "tls/127.0.0.1:7447"
# Where the router container finds its certificate files (compose secrets).
CONTAINER_CERTS = "/run/secrets"

# Every message kind Zenoh's access control knows.
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
# Declaring interest and asking who is alive: what every certified process may do anywhere.
OBSERVE_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
# What only a key's owner may do on it.
OWNER_MESSAGES = ("put", "delete", "declare_queryable", "liveliness_token")
# Who may move the arm, and the keys that move it.
COMMANDERS = ("planner", "ui")
ROBOT_COMMAND_KEYS = (
    "telepick/*/robot/execute",
    "telepick/*/robot/stop",
    "telepick/*/robot/gripper",
    "telepick/*/robot/heartbeat",
)
ROBOT_COMMAND_PUT_KEYS = ("telepick/*/robot/stop", "telepick/*/robot/gripper", "telepick/*/robot/heartbeat")
# What only the robot says or serves.
ROBOT_OUTPUT_KEYS = ("telepick/*/robot/state", "telepick/*/sim/**", "telepick/*/health/robot")


def client_tls(paths: CertPaths) -> dict[str, Any]:
    """``transport/link/tls`` for a client that proves who it is with ``paths``' certificate."""
    return {
        "root_ca_certificate": str(paths.ca),
        "connect_certificate": str(paths.certificate),
        "connect_private_key": str(paths.private_key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def router_tls(paths: CertPaths) -> dict[str, Any]:
    """``transport/link/tls`` for a router: serves TLS, requires client certificates, and
    presents the same certificate when it connects to another router."""
    return {
        "root_ca_certificate": str(paths.ca),
        "listen_certificate": str(paths.certificate),
        "listen_private_key": str(paths.private_key),
        "connect_certificate": str(paths.certificate),
        "connect_private_key": str(paths.private_key),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def _allow(rule_id: str, flows: Sequence[str], messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def _deny(rule_id: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {**_allow(rule_id, ["ingress"], messages, key_exprs), "permission": "deny"}


def own_keys(name: str) -> list[str]:
    """The key expressions a service owns: its prefix, its health token and its log."""
    return [f"telepick/*/{name}/**", f"telepick/*/health/{name}", f"telepick/*/log/{name}"]


def access_control(
    services: Sequence[str] = SERVICE_NAMES, *, commanders: Sequence[str] = COMMANDERS, robot: str = "robot"
) -> dict[str, Any]:
    """Zenoh's ``access_control`` section: default deny, subjects by certificate common name.

    Zenoh allows a message when an allow rule's key expression *includes* the message's, so
    the grants are written per owner: a put or a query on ``telepick/**`` (which would reach
    ``robot/stop``) is included in no grant of a non-commander and is dropped. The deny rules
    state the two promises outright as well, so that a grant widened later cannot undo them.
    """
    names = list(dict.fromkeys([*services, ROUTER_NAME]))
    queryable_prefixes = [s for s in (*keys.SERVICES, "health", "log") if s != robot]
    rules = [
        # Reading is open to every certified process; receiving what passed ingress too.
        _allow("observe", ["ingress"], OBSERVE_MESSAGES, ["telepick/**"]),
        _allow("receive", ["egress"], ALL_MESSAGES, ["telepick/**"]),
        # Asking any service but the robot; replying to what one was asked.
        _allow("ask-services", ["ingress"], ["query"], [f"telepick/*/{p}/**" for p in queryable_prefixes]),
        _allow("reply", ["ingress"], ["reply"], ["telepick/**"]),
        # Moving the arm: the commanders only.
        _allow("command-robot", ["ingress"], ["put", "delete"], ROBOT_COMMAND_PUT_KEYS),
        _allow("ask-robot", ["ingress"], ["query"], ["telepick/*/robot/**"]),
        # The twin's world is the robot's, like its state.
        _allow("robot-twin", ["ingress"], OWNER_MESSAGES, ["telepick/*/sim/**"]),
        # Routers forward whatever their own clients were allowed to send.
        _allow("forward", ["ingress", "egress"], ALL_MESSAGES, ["telepick/**"]),
        _deny("deny-robot-commands", ["put", "delete", "query"], ROBOT_COMMAND_KEYS),
        _deny("deny-robot-outputs", ["put", "delete", "liveliness_token"], ROBOT_OUTPUT_KEYS),
        _deny("deny-robot-serving", ["declare_queryable", "reply"], ["telepick/*/robot/**"]),
    ]
    subjects = [{"id": n, "cert_common_names": [n]} for n in names]
    policies: list[dict[str, Any]] = []
    for name in services:
        rules.append(_allow(f"own-{name}", ["ingress"], OWNER_MESSAGES, own_keys(name)))
        granted = ["observe", "receive", "ask-services", "reply", f"own-{name}"]
        if name in commanders:
            granted += ["command-robot", "ask-robot"]
        else:
            granted.append("deny-robot-commands")
        if name == robot:
            granted.append("robot-twin")
        else:
            granted += ["deny-robot-outputs", "deny-robot-serving"]
        policies.append({"id": name, "rules": granted, "subjects": [name]})
    policies.append({"id": ROUTER_NAME, "rules": ["forward"], "subjects": [ROUTER_NAME]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def check_secure_endpoints(endpoints: Sequence[str]) -> list[str]:
    """``endpoints`` if every one is ``tls/``; a ConfigError names the first that is not."""
    for endpoint in endpoints:
        if not endpoint.startswith("tls/"):
            raise ConfigError(f"the secure bus listens and connects on tls/ endpoints only, not {endpoint!r}")
    return list(endpoints)


def secure_router_config(
    paths: CertPaths,
    *,
    listen: Sequence[str] = (DEFAULT_SECURE_ENDPOINT,),
    connect: Sequence[str] = (),
    services: Sequence[str] = SERVICE_NAMES,
) -> dict[str, Any]:
    """The secure router's Zenoh configuration as a JSON-able dict."""
    return {
        "mode": "router",
        "listen": {"endpoints": check_secure_endpoints(listen)},
        "connect": {"endpoints": check_secure_endpoints(connect)},
        # Peers are found by endpoint only: nothing answers or sends scouting on the network.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": router_tls(paths)}},
        "access_control": access_control(services),
    }


def render_router_json5(
    *,
    certs: str = CONTAINER_CERTS,
    listen: Sequence[str] = ("tls/[::]:7447",),
    connect: Sequence[str] = (),
) -> str:
    """The text of ``deploy/zenoh/router.json5`` (the ``eclipse/zenoh`` container's config)."""
    paths = CertPaths(Path(certs) / "ca.pem", Path(certs) / f"{ROUTER_NAME}.pem", Path(certs) / f"{ROUTER_NAME}.key")
    config = secure_router_config(paths, listen=listen, connect=connect)
    header = (
        "// The telepick router in the eclipse/zenoh container: TLS only, client certificates\n"
        "// required, access control keyed on certificate common names.\n"
        "// GENERATED by telepick.secure.render_router_json5 -- do not edit by hand; regenerate with\n"
        "//   python -c 'from telepick.secure import render_router_json5; print(render_router_json5(), end=\"\")' \\\n"
        "//     > deploy/zenoh/router.json5\n"
        "// tests/integration/test_secure_bus.py fails when this file and the code disagree.\n"
        "// Two hosts: compose passes the other router as zenohd --cfg connect/endpoints:[...]\n"
        "// (TELEPICK_ROUTER_CONNECT), see deploy/README.md.\n"
    )
    return header + json.dumps(config, indent=2) + "\n"


def service_cert_paths(directory: Path | str, name: str) -> CertPaths:
    """A service's certificate files in ``directory``; ConfigError when one is missing."""
    paths = cert_paths(directory, name)
    missing = paths.missing()
    if missing:
        raise ConfigError(
            f"no certificate for {name!r}: {', '.join(map(str, missing))} missing (run: telepick certs {directory})"
        )
    return paths
