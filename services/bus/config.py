"""Zenoh configuration builder and ``open_session``.

The wiring measured fastest on one machine (``../shared/REFERENCE.md`` section 7): an embedded
router (``mode: "router"``, gossip on) and services as peers with gossip on that ``connect`` to the
router and ``listen`` on ``tcp/127.0.0.1:0``, so peers then talk directly. Defaults are loopback
only with multicast scouting off. Configuration is data: endpoints come from the caller (profile,
command line), never from this module.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from services.errors import InputError

#: Listen endpoint of a peer: loopback, port chosen by the OS.
PEER_LISTEN = "tcp/127.0.0.1:0"
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})(#.*)?$")
_MODES = ("router", "peer", "client")


def check_endpoint(field: str, value: object) -> str:
    """Validate a zenoh endpoint such as ``tcp/127.0.0.1:7447``.

    Raises
    ------
    InputError
        Naming ``field`` and the value when it is not ``<proto>/<host>:<port>`` with port <= 65535.
    """
    if not isinstance(value, str):
        raise InputError(f"{field}: {value!r} is not an endpoint string like tcp/127.0.0.1:7447")
    m = _ENDPOINT.match(value)
    if not m or int(m.group(3)) > 65535:
        raise InputError(f"{field}: {value!r} is not an endpoint like tcp/127.0.0.1:7447")
    return value


def _endpoints(field: str, value: str | Sequence[str] | None) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise InputError(f"{field}: {value!r} is not an endpoint or a list of endpoints")
    return [check_endpoint(field, v) for v in value]


def config_dict(
    mode: str,
    *,
    listen: str | Sequence[str] | None = None,
    connect: str | Sequence[str] | None = None,
    gossip: bool = True,
    multicast: bool = False,
    lease_ms: int | None = None,
    timestamping: bool = False,
    adminspace: bool = False,
) -> dict[str, Any]:
    """Zenoh configuration as a plain dict (keys are zenoh json5 paths, e.g. ``listen/endpoints``).

    Parameters
    ----------
    mode : {"router", "peer", "client"}
    listen, connect : endpoint or list of endpoints, e.g. ``"tcp/127.0.0.1:7447"``.
    gossip : gossip scouting (peers learn each other through the router and connect directly).
    multicast : multicast scouting; off by default (loopback only, no LAN discovery).
    lease_ms : transport lease [ms]; a frozen process is declared dead after about this long
        (zenoh default 10000; 1000 gives about 0.8 s). None keeps zenoh's default.
    timestamping : let this node stamp samples with an HLC timestamp.
    adminspace : expose the ``@/<zid>/...`` admin space (the router uses it to report its locators).
    """
    if mode not in _MODES:
        raise InputError(f"mode: {mode!r} is not one of {', '.join(_MODES)}")
    cfg: dict[str, Any] = {
        "mode": mode,
        "scouting/multicast/enabled": bool(multicast),
        "scouting/gossip/enabled": bool(gossip),
    }
    lst = _endpoints("listen", listen)
    con = _endpoints("connect", connect)
    if lst:
        cfg["listen/endpoints"] = lst
    if con:
        cfg["connect/endpoints"] = con
    if lease_ms is not None:
        if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or not 100 <= lease_ms <= 3_600_000:
            raise InputError(f"lease_ms: {lease_ms!r} is not an integer in [100, 3600000] ms")
        cfg["transport/link/tx/lease"] = lease_ms
    if timestamping:
        cfg["timestamping/enabled"] = {"router": True, "peer": True, "client": True}
    if adminspace:
        cfg["adminspace/enabled"] = True
    return cfg


def router_config(listen: str | Sequence[str], *, connect: str | Sequence[str] | None = None,
                  lease_ms: int | None = None) -> dict[str, Any]:
    """Embedded router: listens on ``listen``, optionally bridges to other routers (``connect``)."""
    if not _endpoints("listen", listen):
        raise InputError("listen: a router needs at least one listen endpoint")
    return config_dict("router", listen=listen, connect=connect, gossip=True, lease_ms=lease_ms,
                       adminspace=True)


def peer_config(router: str | Sequence[str], *, listen: str | Sequence[str] | None = PEER_LISTEN,
                lease_ms: int | None = None) -> dict[str, Any]:
    """Service peer: gossip on, connects to the router(s), listens on loopback with an OS port."""
    if not _endpoints("router", router):
        raise InputError("router: a peer needs the endpoint of a router to connect to")
    cfg = config_dict("peer", listen=listen, connect=router, gossip=True, lease_ms=lease_ms)
    # gossip finds the other peers of this host; never a router of another host (a lab's routers
    # bridge the hosts, deploy/lab/): a peer linked to several routers loses its routes when one goes
    cfg["scouting/gossip/autoconnect"] = {"peer": ["peer"]}
    return cfg


def client_config(router: str | Sequence[str], *, lease_ms: int | None = None) -> dict[str, Any]:
    """Client of a router (no direct peer links; everything goes through the router)."""
    if not _endpoints("router", router):
        raise InputError("router: a client needs the endpoint of a router to connect to")
    return config_dict("client", connect=router, gossip=False, lease_ms=lease_ms)


def to_zenoh(cfg: dict[str, Any], base_file: str | Path | None = None):
    """Build a ``zenoh.Config`` from a dict of json5 paths, on top of a json5 file if given."""
    import zenoh

    conf = load_config_file(base_file) if base_file is not None else zenoh.Config()
    for key, value in cfg.items():
        try:
            conf.insert_json5(key, json.dumps(value))
        except Exception as exc:  # zenoh reports bad values as ZError
            raise InputError(f"zenoh config {key}: {value!r} rejected ({exc})") from exc
    return conf


def load_config_file(path: str | Path):
    """Load a zenoh json5 configuration file (``deploy/*.json5``)."""
    import zenoh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"zenoh config file: {str(p)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(p))
    except Exception as exc:
        raise InputError(f"zenoh config file {str(p)!r}: {exc}") from exc


def open_session(
    router: str | Sequence[str] | None = None,
    *,
    mode: str = "peer",
    listen: str | Sequence[str] | None = None,
    lease_ms: int | None = None,
    config_file: str | Path | None = None,
):
    """Open a zenoh session with the ecopilot defaults.

    Parameters
    ----------
    router : endpoint(s) of the router to connect to (peer or client); for ``mode="router"``
        the other routers to bridge to (may be None).
    mode : "peer" (default, the fast wiring), "client" or "router".
    listen : override the listen endpoints (peer default ``tcp/127.0.0.1:0``).
    lease_ms : transport lease [ms], see :func:`config_dict`.
    config_file : a zenoh json5 file used as the base (e.g. ``deploy/zenoh-lab-*.json5``); the
        explicit arguments above are applied on top of it.

    Returns
    -------
    zenoh.Session
    """
    import zenoh

    if config_file is not None:
        # the file is the base; only what the caller gives explicitly is applied on top
        cfg: dict[str, Any] = {}
        if router is not None:
            cfg["connect/endpoints"] = _endpoints("router", router)
        if listen is not None:
            cfg["listen/endpoints"] = _endpoints("listen", listen)
        if lease_ms is not None:
            cfg["transport/link/tx/lease"] = config_dict("peer", lease_ms=lease_ms)["transport/link/tx/lease"]
    elif mode == "router":
        if listen is None:
            raise InputError("listen: None; a router needs a listen endpoint such as tcp/127.0.0.1:7447")
        cfg = router_config(listen, connect=router, lease_ms=lease_ms)
    elif mode == "peer":
        if router is None:
            raise InputError("router: None; a peer needs a router endpoint such as tcp/127.0.0.1:7447")
        cfg = peer_config(router, listen=listen if listen is not None else PEER_LISTEN, lease_ms=lease_ms)
    elif mode == "client":
        if router is None:
            raise InputError("router: None; a client needs a router endpoint such as tcp/127.0.0.1:7447")
        cfg = client_config(router, lease_ms=lease_ms)
    else:
        raise InputError(f"mode: {mode!r} is not one of {', '.join(_MODES)}")
    return zenoh.open(to_zenoh(cfg, config_file))


def router_locators(session, timeout: float = 2.0) -> list[str]:
    """Locators a router session actually listens on (resolves ``:0`` ports), via its admin space."""
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/router", timeout=timeout):
        ok = reply.ok
        if ok is None:
            continue
        try:
            return list(json.loads(ok.payload.to_bytes()).get("locators") or [])
        except ValueError:
            continue
    return []
