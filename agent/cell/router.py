"""`pickcell router`: a Zenoh router (eclipse-zenoh in router mode) until SIGINT/SIGTERM, and the
deploy configs of cell and plant routers (mutual TLS + access control by certificate CN).

Certificate scheme (see deploy/make-certs.sh and docs/deploy.md): every agent holds a
client certificate whose CN is `<role>.<cell_id>` (`vision.cell-1`), the cell router's is
`router.<cell_id>`, the plant router's `router.<plant_id>`. The access control below grants each
CN only the key expressions its role needs; everything else is denied. Flows are seen from the
router: ingress = from that subject, egress = to it (docs/notes/zenoh.md, access control).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from schemas.bus import open_session, zenoh_config_json
from schemas.config import MAX_MESSAGE_BYTES
from schemas.errors import ConfigError
from schemas.keys import ROOT, _chunk

log = logging.getLogger(__name__)

#: The agent identities of a cell and what each may do (docs/deploy.md).
ROLES: dict[str, str] = {
    "vision": "publishes vision/** (detections, preview), serves the vision/latest query",
    "robot": ("publishes robot/** and jobs/**, serves the operator/** actions; reads amr/** and "
              "vision/detections, queries vision/latest"),
    "amr": "publishes amr/** (deliveries); reads jobs/** and robot/**, queries them",
    "record": ("the recorder and failed-job snapshot service (`pickcell record`): reads everything of the cell, "
               "declares its own alive/record/** token; publishes nothing"),
    "ros2": ("the ROS 2 side (`pickcell ros2` and a ROS 2 machine's rmw_zenoh session): reads what monitor reads; "
             "publishes, subscribes, serves and asks only ROS 2 keys of its domain (<domain>/**, @ros2_lv/<domain>/**); "
             "nothing under pickcell/**"),
    "monitor": ("reads everything of the cell, queries vision/latest and the job history (robot/jobs, "
                "robot/picture); publishes nothing, no operator actions"),
    "operator": ("queries the operator/** actions the robot agent serves (clear-attention, pause, resume, retry, "
                 "ack, unlock-protective-stop) and reads what monitor reads; publishes nothing"),
}
ROS2_DOMAIN_ID = 0  # the ROS_DOMAIN_ID the ros2 identity is granted (pickcell ros2 --domain-id)


def ros2_keys(domain_id: int = ROS2_DOMAIN_ID) -> tuple[list[str], list[str]]:
    """(data keys, liveliness keys) of ROS 2 over rmw_zenoh on one domain. `@adv` is a verbatim chunk
    (no wildcard matches it): the caches and the publisher detection of transient-local topics."""
    d = int(domain_id)
    return [f"{d}/**", f"{d}/**/@adv/**"], [f"@ros2_lv/{d}/**", f"{d}/**/@adv/**"]


def run_router(listen: list[str], connect: list[str], zenoh_config: Path | None = None,
               stop: threading.Event | None = None) -> None:
    """Serve until SIGINT/SIGTERM (or until `stop` is set).

    With `zenoh_config` (a JSON5 file, e.g. from `pickcell deploy router-config`) its listen and
    connect endpoints are kept unless `listen`/`connect` are given; the mode is forced to router.
    """
    import zenoh

    if zenoh_config is not None:
        try:
            conf = zenoh.Config.from_file(str(zenoh_config))
        except Exception as e:
            raise ConfigError(f"invalid zenoh config {zenoh_config}: {str(e).split(' at /', 1)[0]}") from None
        conf.insert_json5("mode", '"router"')
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        endpoints = json.loads(conf.get_json("listen/endpoints") or "[]")
        zenoh.init_log_from_env_or("error")
        try:
            session = zenoh.open(conf)
        except Exception as e:
            raise ConfigError(f"cannot start router from {zenoh_config}: {str(e).split(' at /', 1)[0]}") from None
    else:
        endpoints = listen
        session = open_session(zenoh_config_json(mode="router", listen=listen, connect=connect))
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    log.warning("router %s listening on %s", session.zid(), ", ".join(map(str, endpoints)))

    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()


# ----------------------------------------------------------------------------- deploy configs

Grant = tuple[str, list[str], list[str], list[str]]  # (name, messages, flows, key_exprs)


def identity_cn(role: str, cell_id: str) -> str:
    """The certificate CN of an identity: `vision.cell-1`, `router.cell-1`, `router.plant`."""
    return f"{_chunk(role, 'role')}.{_chunk(cell_id, 'cell id')}"


def _publish(keys: list[str]) -> list[Grant]:
    # The egress declare_subscriber is not optional: a client's declared Publisher filters on the
    # subscribers the router tells it about (write-side filtering). Without it, the first sample
    # goes out and every later one is silently dropped by the publisher itself (zenoh 1.10.2).
    # `tell_publishers` widens it to the readers' wider key expressions (a recorder's c/**).
    return [("publish", ["put", "delete"], ["ingress"], keys),
            ("publish-matching", ["declare_subscriber"], ["egress"], keys)]


def tell_publishers(grants: dict[str, list[Grant]]) -> dict[str, list[Grant]]:
    """Each identity's publish-matching grant also lets through the declarations of every
    subscription any identity of the same router may declare that intersects what it publishes
    without being inside it: the recorder's, the monitor's and the operator's `pickcell/<cell>/**`
    for vision/**. The router forwards a subscriber's declaration with the subscriber's own key
    expression; an ACL rule passes it only when the rule's key expressions include it. Without this,
    a cell-wide reader (`pickcell record`, the operator page, the ROS 2 bridge) with no other
    subscriber on a key got the publisher's first sample and nothing after it, whichever started
    first (zenoh 1.10.2, measured: tests/deploy/test_record_ros2_acl.py)."""
    from zenoh import KeyExpr

    readers = [k for gs in grants.values() for (name, _m, _f, keys) in gs if name == "subscribe" for k in keys]
    out: dict[str, list[Grant]] = {}
    for cn, gs in grants.items():
        published = [KeyExpr(k) for (name, _m, _f, keys) in gs if name == "publish" for k in keys]
        wider = []
        for r in dict.fromkeys(readers):
            rk = KeyExpr(r)
            if any(rk.intersects(p) for p in published) and not any(p.includes(rk) for p in published):
                wider.append(r)
        out[cn] = [(name, m, f, keys + [w for w in wider if w not in keys]) if name == "publish-matching"
                   else (name, m, f, keys) for (name, m, f, keys) in gs]
    return out


def _serve(keys: list[str]) -> list[Grant]:  # declare a queryable, get its queries, reply
    return [("serve", ["declare_queryable", "reply"], ["ingress"], keys),
            ("serve-query", ["query"], ["egress"], keys)]


def _subscribe(keys: list[str]) -> list[Grant]:  # declare a subscriber, receive the samples
    return [("subscribe", ["declare_subscriber"], ["ingress"], keys),
            ("subscribe-recv", ["put", "delete"], ["egress"], keys)]


def _ask(keys: list[str]) -> list[Grant]:  # send a query, receive the replies
    # egress declare_queryable: a declared Querier filters on the queryables it is told about
    return [("ask", ["query"], ["ingress"], keys), ("ask-reply", ["reply"], ["egress"], keys),
            ("ask-matching", ["declare_queryable"], ["egress"], keys)]


def _token(keys: list[str]) -> list[Grant]:
    return [("token", ["liveliness_token"], ["ingress"], keys)]


def _watch(keys: list[str]) -> list[Grant]:  # liveliness subscriber / liveliness get
    return [("watch", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], keys),
            ("watch-recv", ["liveliness_token", "reply"], ["egress"], keys)]


def role_grants(role: str, cell_id: str) -> list[Grant]:
    """What one agent identity of `cell_id` may do on its cell's router (or the plant router)."""
    c = f"{ROOT}/{_chunk(cell_id, 'cell id')}"
    alive = [f"{c}/alive/**"]
    own_alive = [f"{c}/alive/{role}/**"]
    if role == "vision":
        return _publish([f"{c}/vision/**"]) + _serve([f"{c}/vision/**"]) + _token(own_alive)
    operator = [f"{c}/operator/**"]  # operator actions: served by robot, asked by operator only
    history = [f"{c}/robot/jobs", f"{c}/robot/picture"]  # read-only queries of the journal (the operator view)
    if role == "robot":
        mine = [f"{c}/robot/**", f"{c}/jobs/**"]
        return (_publish(mine) + _serve(mine + operator) + _subscribe([f"{c}/amr/**", f"{c}/vision/detections"])
                + _ask([f"{c}/vision/latest", f"{c}/amr/**"]) + _token(own_alive) + _watch(alive))
    if role == "amr":
        mine = [f"{c}/amr/**"]
        return (_publish(mine) + _serve(mine) + _subscribe([f"{c}/jobs/**", f"{c}/robot/**"])
                + _ask([f"{c}/jobs/**", f"{c}/robot/**"]) + _token(own_alive) + _watch(alive))
    if role == "monitor":
        return _subscribe([f"{c}/**"]) + _ask([f"{c}/vision/latest"] + history) + _watch(alive)
    if role == "operator":  # the monitor's reads, plus the operator actions (which move the arm's state)
        return _subscribe([f"{c}/**"]) + _ask([f"{c}/vision/latest"] + history + operator) + _watch(alive)
    if role == "record":
        return _subscribe([f"{c}/**"]) + _watch(alive) + _token(own_alive)
    if role == "ros2":  # reads the cell; everything it may write is ROS 2 traffic of its domain
        data, lv = ros2_keys()
        return (_subscribe([f"{c}/**"] + data) + _publish(data) + _serve(data) + _ask(data) + _token(lv)
                + _watch(alive + lv))
    raise ConfigError(f"unknown identity role {role!r}; known: {', '.join(ROLES)}")


def link_grants(export: list[str], import_: list[str], export_alive: list[str],
                import_alive: list[str]) -> list[Grant]:
    """A router-to-router link seen from one router: `export` flows to the neighbour, `import`
    comes from it. Routers also forward declarations, hence the declare_* grants both ways."""
    return [
        ("export", ["put", "delete", "declare_queryable", "reply"], ["egress"], export),
        ("export-interest", ["declare_subscriber", "query"], ["ingress"], export),
        ("import", ["put", "delete", "declare_queryable", "reply"], ["ingress"], import_),
        ("import-interest", ["declare_subscriber", "query"], ["egress"], import_),
        ("export-alive", ["liveliness_token", "reply"], ["egress"], export_alive),
        ("export-alive-interest", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], export_alive),
        ("import-alive", ["liveliness_token", "reply"], ["ingress"], import_alive),
        ("import-alive-interest", ["declare_liveliness_subscriber", "liveliness_query"], ["egress"], import_alive),
    ]


def crossing_keys(cell_id: str) -> dict[str, list[str]]:
    """What crosses between a cell router and the plant router. vision/** stays in the cell, and so
    does operator/**: an operator action is asked by `operator.<cell>` on the cell's own router.
    A plant-level operator (asking from the plant router) would need operator/** among the keys the
    cell exports (queryable declarations and replies out, queries in) and a plant identity allowed
    to ask: its own decision, not made here."""
    c = f"{ROOT}/{_chunk(cell_id, 'cell id')}"
    return {"up": [f"{c}/jobs/**", f"{c}/robot/**"], "down": [f"{c}/amr/**"],
            "up_alive": [f"{c}/alive/**"], "down_alive": [f"{c}/alive/amr/**"]}


class _Acl:
    def __init__(self) -> None:
        self.rules: list[dict[str, Any]] = []
        self.subjects: list[dict[str, Any]] = []
        self.policies: list[dict[str, Any]] = []

    def add(self, cn: str, grants: list[Grant]) -> None:
        ids = []
        for i, (name, messages, flows, keys) in enumerate(grants):
            rid = f"{cn}:{i}:{name}"
            self.rules.append({"id": rid, "permission": "allow", "messages": messages, "flows": flows,
                               "key_exprs": keys})
            ids.append(rid)
        self.subjects.append({"id": cn, "cert_common_names": [cn]})
        self.policies.append({"id": f"{cn}:policy", "subjects": [cn], "rules": ids})

    def conf(self) -> dict[str, Any]:
        return {"enabled": True, "default_permission": "deny", "rules": self.rules,
                "subjects": self.subjects, "policies": self.policies}


def _tls_block(certs_dir: Path, with_connect: bool) -> dict[str, Any]:
    d = certs_dir
    tls: dict[str, Any] = {
        "root_ca_certificate": str(d / "ca.pem"),
        "listen_certificate": str(d / "router.pem"),
        "listen_private_key": str(d / "router.key"),
        "enable_mtls": True,
    }
    if with_connect:  # the link to the plant router is mutual TLS too, with the same certificate
        tls["connect_certificate"] = str(d / "router.pem")
        tls["connect_private_key"] = str(d / "router.key")
        tls["verify_name_on_connect"] = True
    return tls


def _check_endpoints(endpoints: Sequence[str], what: str) -> None:
    for e in endpoints:
        if not e.startswith(("tls/", "quic/")):
            raise ConfigError(f"{what} endpoint {e!r} is not encrypted: use tls/HOST:PORT (mutual TLS)")


def _router_conf(listen: Sequence[str], connect: Sequence[str], certs_dir: Path, acl: _Acl) -> dict[str, Any]:
    _check_endpoints(listen, "listen")
    _check_endpoints(connect, "connect")
    if not listen:
        raise ConfigError("a router needs at least one listen endpoint, e.g. tls/0.0.0.0:7447")
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        # No multicast scouting and no gossip: every link is explicit (agents connect to this
        # router, this router connects to the plant router), so no peer can route around the ACL.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # A message over MAX_MESSAGE_BYTES is dropped before it is reassembled (zenoh's default, 1 GiB,
        # lets one hostile client make the router buffer it all).
        "transport": {"link": {"tls": _tls_block(certs_dir, with_connect=bool(connect)),
                               "rx": {"max_message_size": MAX_MESSAGE_BYTES}},
                      "shared_memory": {"enabled": False}},  # see schemas.bus.zenoh_config_json
        "access_control": acl.conf(),
    }
    if connect:  # fast reconnect to the plant router after it restarts (docs/notes/zenoh.md, faults and reconnection)
        conf["connect"]["retry"] = {"period_init_ms": 100, "period_max_ms": 2000, "period_increase_factor": 2}
    return conf


def cell_router_config(cell_id: str, certs_dir: Path, listen: Sequence[str] = ("tls/0.0.0.0:7447",),
                       connect: Sequence[str] = (), plant_id: str = "plant",
                       roles: Sequence[str] = tuple(ROLES)) -> dict[str, Any]:
    """The zenoh config of a cell router: mutual TLS on `listen`, default-deny access control with
    one policy per agent identity of `cell_id` and, when `connect` names a plant router, a policy
    for the link to it (CN `router.<plant_id>`). Certificates are read from `certs_dir` (the
    layout of deploy/make-certs.sh)."""
    acl = _Acl()
    for cn, grants in tell_publishers({identity_cn(r, cell_id): role_grants(r, cell_id) for r in roles}).items():
        acl.add(cn, grants)
    if connect:
        k = crossing_keys(cell_id)
        acl.add(identity_cn("router", plant_id), link_grants(k["up"], k["down"], k["up_alive"], k["down_alive"]))
    return _router_conf(listen, connect, certs_dir, acl)


def plant_router_config(cell_ids: Sequence[str], certs_dir: Path,
                        listen: Sequence[str] = ("tls/0.0.0.0:7447",), plant_id: str = "plant",
                        ) -> dict[str, Any]:
    """The plant router: each cell router `router.<cell>` may exchange only its cell's crossing
    keys; an AMR bridge `amr.<cell>` may connect here instead of to its cell; `monitor.<plant_id>`
    reads the crossing keys of every cell."""
    if not cell_ids:
        raise ConfigError("a plant router needs at least one --cell")
    grants: dict[str, list[Grant]] = {}
    monitor: list[Grant] = []
    for cell in cell_ids:
        k = crossing_keys(cell)
        grants[identity_cn("router", cell)] = link_grants(k["down"], k["up"], k["down_alive"], k["up_alive"])
        grants[identity_cn("amr", cell)] = role_grants("amr", cell)
        monitor += _subscribe(k["up"] + k["down"]) + _watch(k["up_alive"])
    grants[identity_cn("monitor", plant_id)] = monitor
    acl = _Acl()
    for cn, gs in tell_publishers(grants).items():
        acl.add(cn, gs)
    return _router_conf(listen, (), certs_dir, acl)


def _flat(v: Any) -> bool:
    if isinstance(v, dict):
        return all(not isinstance(x, dict | list) or (isinstance(x, list) and all(not isinstance(y, dict | list) for y in x))
                   for x in v.values())
    return not isinstance(v, list) or all(not isinstance(y, dict | list) for y in v)


def _dump(v: Any, indent: int) -> str:
    """JSON with every 'leaf' object (an ACL rule, a subject) on one line, for review."""
    if _flat(v) and not (isinstance(v, dict) and indent == 0):
        return json.dumps(v)
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(v, dict):
        items = [f"{inner}{json.dumps(k)}: {_dump(x, indent + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    return "[\n" + ",\n".join(f"{inner}{_dump(x, indent + 1)}" for x in v) + f"\n{pad}]"


def render_json5(conf: dict[str, Any], header: str) -> str:
    """JSON5 text (JSON is JSON5) with a `//` comment header."""
    lines = [f"// {line}".rstrip() for line in header.strip().splitlines()]
    return "\n".join(lines) + "\n" + _dump(conf, 0) + "\n"
