"""The committed deploy files: router configs load in zenoh and match the renderer, systemd units
parse, the renderer refuses unencrypted endpoints."""

from __future__ import annotations

import configparser
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from agent.cell.router import (
    ROLES,
    cell_router_config,
    identity_cn,
    plant_router_config,
    render_json5,
)
from schemas import keys
from schemas.errors import ConfigError
from tests.conftest import REPO, pickcell_cmd

DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
EXAMPLES = {  # file -> the `pickcell deploy` arguments of deploy/render-examples.sh
    "router.cell-1.json5": ["router-config", "--cell", "cell-1", "--certs", "/etc/pickcell/tls",
                            "--listen", "tls/0.0.0.0:7447"],
    "topology/cell-1.json5": ["router-config", "--cell", "cell-1", "--certs", "/etc/pickcell/tls",
                              "--listen", "tls/0.0.0.0:7447", "--connect", "tls/plant-router:7447"],
    "topology/cell-2.json5": ["router-config", "--cell", "cell-2", "--certs", "/etc/pickcell/tls",
                              "--listen", "tls/0.0.0.0:7447", "--connect", "tls/plant-router:7447"],
    "topology/plant.json5": ["plant-config", "--cell", "cell-1", "--cell", "cell-2", "--certs",
                             "/etc/pickcell/tls", "--listen", "tls/0.0.0.0:7447"],
}


def run_pickcell(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*pickcell_cmd(), *args], cwd=REPO, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_example_configs_load_in_zenoh_and_match_the_renderer(name):
    import zenoh

    path = DEPLOY / name
    conf = zenoh.Config.from_file(str(path))
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert all(e.startswith("tls/") for e in json.loads(conf.get_json("listen/endpoints")))
    res = run_pickcell("deploy", *EXAMPLES[name])
    assert res.returncode == 0, res.stderr
    assert res.stdout == path.read_text(), f"{name} is stale: run deploy/render-examples.sh"


def test_acl_subjects_are_the_certificate_cns():
    conf = cell_router_config("cell-7", Path("/c"), ["tls/127.0.0.1:1"])
    cns = {cn for s in conf["access_control"]["subjects"] for cn in s["cert_common_names"]}
    assert cns == {"vision.cell-7", "robot.cell-7", "amr.cell-7", "monitor.cell-7", "operator.cell-7", "record.cell-7",
                   "ros2.cell-7"}
    keys = {k for r in conf["access_control"]["rules"] if not r["id"].startswith("ros2.") for k in r["key_exprs"]}
    assert all(k.startswith("pickcell/cell-7/") for k in keys)
    ros2 = {k for r in conf["access_control"]["rules"] if r["id"].startswith("ros2.") for k in r["key_exprs"]}
    assert {k for k in ros2 if not k.startswith("pickcell/cell-7/")} == {"0/**", "0/**/@adv/**", "@ros2_lv/0/**"}
    vision_puts = [r for r in conf["access_control"]["rules"]
                   if r["id"].startswith("vision.") and "put" in r["messages"] and r["flows"] == ["ingress"]]
    assert [r["key_exprs"] for r in vision_puts] == [["pickcell/cell-7/vision/**"]]


def _allowed(conf: dict, message: str, flow: str, key: str) -> set[str]:
    """The subjects with a rule allowing `message` in `flow` on a key expression that includes `key`."""
    import zenoh

    acl = conf["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    return {subject for pol in acl["policies"] for subject in pol["subjects"] for rid in pol["rules"]
            if message in rules[rid]["messages"] and flow in rules[rid]["flows"]
            and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in rules[rid]["key_exprs"])}


CELL_WIDE = ("vision.cell-7", "pickcell/cell-7/**")  # a recorder's subscription, which vision must be told of


@pytest.mark.parametrize("make,min_checked,told", [
    (lambda: cell_router_config("cell-7", Path("/c"), ["tls/127.0.0.1:1"]), 4, CELL_WIDE),
    (lambda: cell_router_config("cell-7", Path("/c"), ["tls/127.0.0.1:1"], connect=["tls/plant:7447"]), 4, CELL_WIDE),
    (lambda: plant_router_config(["cell-7", "cell-8"], Path("/c"), ["tls/127.0.0.1:1"]), 2, None),
], ids=["cell", "cell-with-plant", "plant"])
def test_every_publisher_is_told_of_every_subscriber_that_may_read_it(make, min_checked, told):
    """A declared publisher sends only to subscribers it has been told of (write-side filtering),
    so every key expression an identity may subscribe to must pass, as a declaration, to every
    identity publishing something it intersects. (What else passes is the declarations' key
    expressions of the same cell: a rule on pickcell/<cell>/** includes every key below it.)"""
    import zenoh

    conf = make()
    acl = conf["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}

    def keys_of(subject: str, message: str, flow: str) -> list[str]:
        return [k for pol in acl["policies"] if subject in pol["subjects"] for rid in pol["rules"]
                if message in rules[rid]["messages"] and flow in rules[rid]["flows"] for k in rules[rid]["key_exprs"]]

    subjects = [s for pol in acl["policies"] for s in pol["subjects"]]
    subscribed = {k for s in subjects for k in keys_of(s, "declare_subscriber", "ingress")}
    checked = 0
    for s in subjects:
        if s.startswith("router."):
            continue  # a router link: routers route on declarations, they do not filter on them
        published = [zenoh.KeyExpr(k) for k in keys_of(s, "put", "ingress")]
        for k in subscribed:
            if any(zenoh.KeyExpr(k).intersects(p) for p in published):
                assert s in _allowed(conf, "declare_subscriber", "egress", k), (s, k)
                checked += 1
    assert checked >= min_checked
    if told is not None:
        assert told[0] in _allowed(conf, "declare_subscriber", "egress", told[1])


@pytest.mark.parametrize("action", ["clear-attention", "pause", "unlock-protective-stop"])
def test_operator_actions_are_served_by_robot_and_asked_by_operator_only(action):
    """operator/** : the robot identity serves it, only operator.<cell> may ask, and it does not
    cross the cell/plant link (the plant router's ACL and the cell's link policy leave it out)."""
    key = keys.operator_key("cell-7", action)
    cell = cell_router_config("cell-7", Path("/c"), ["tls/127.0.0.1:1"], connect=["tls/plant:7447"])
    assert _allowed(cell, "query", "ingress", key) == {"operator.cell-7"}
    assert _allowed(cell, "reply", "egress", key) == {"operator.cell-7"}
    assert _allowed(cell, "declare_queryable", "egress", key) == {"operator.cell-7"}
    assert _allowed(cell, "declare_queryable", "ingress", key) == {"robot.cell-7"}
    assert _allowed(cell, "reply", "ingress", key) == {"robot.cell-7"}
    assert _allowed(cell, "query", "egress", key) == {"robot.cell-7"}  # not router.plant
    assert _allowed(cell, "put", "ingress", key) == set()  # nobody publishes there
    plant = plant_router_config(["cell-7"], Path("/c"), ["tls/127.0.0.1:1"])
    for message in ("query", "reply", "declare_queryable"):
        for flow in ("ingress", "egress"):
            assert _allowed(plant, message, flow, key) == set(), (message, flow)
    assert "operator" in ROLES and identity_cn("operator", "cell-7") == "operator.cell-7"


def test_plant_config_scopes_each_cell_router_to_its_cell():
    conf = plant_router_config(["a", "b"], Path("/c"), ["tls/127.0.0.1:1"])
    acl = conf["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    for pol in acl["policies"]:
        (subject,) = pol["subjects"]
        cell = subject.split(".", 1)[1]
        if subject.startswith(("router.", "amr.")):
            assert all(k.startswith(f"pickcell/{cell}/") for rid in pol["rules"] for k in rules[rid]["key_exprs"])
    crossing = {k for r in acl["rules"] for k in r["key_exprs"]}
    assert not any("/vision/" in k for k in crossing), "vision/** must stay inside the cell"


@pytest.mark.parametrize("args,match", [
    (["router-config", "--cell", "c", "--certs", "/x", "--listen", "tcp/0.0.0.0:7447"], "not encrypted"),
    (["router-config", "--cell", "c", "--certs", "/x", "--connect", "tcp/plant:7447"], "not encrypted"),
    (["router-config", "--cell", "bad/cell", "--certs", "/x"], "invalid cell id"),
])
def test_renderer_refuses_bad_input_with_one_line(args, match):
    res = run_pickcell("deploy", *args)
    assert res.returncode == 2
    assert match in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(ConfigError):
        cell_router_config("c", Path("/x"), ["tcp/0.0.0.0:7447"])


def test_router_with_a_broken_config_file_fails_with_one_line(tmp_path):
    bad = tmp_path / "router.json5"
    bad.write_text(render_json5({"mode": "router", "transport": {"link": {"tls": {"server_certificate": "x"}}}}, "x"))
    res = run_pickcell("router", "--zenoh-config", str(bad))
    assert res.returncode == 2
    assert "invalid zenoh config" in res.stderr and "Traceback" not in res.stderr


def test_systemd_units_parse():
    assert {u.name for u in UNITS} == {"pickcell-router.service", "pickcell-vision.service", "pickcell-robot.service",
                                      "pickcell-record.service", "pickcell-ros2.service"}
    for unit in UNITS:
        cp = configparser.ConfigParser(strict=True, interpolation=None)
        cp.optionxform = str  # systemd keys are case-sensitive
        cp.read_string(unit.read_text())
        svc = cp["Service"]
        assert svc["User"] == "pickcell" and svc["Restart"] == "on-failure"
        exec_start = svc["ExecStart"].split()
        command = unit.stem.removeprefix("pickcell-")
        assert exec_start[:2] == ["/opt/pickcell/.venv/bin/pickcell", command]
        if command == "router":
            assert exec_start[2:] == ["--zenoh-config", "/etc/pickcell/router.json5"]
        else:  # agents: mutual TLS with their own identity
            i = exec_start.index("--tls")
            assert exec_start[i + 1] == "/etc/pickcell/tls"
            assert exec_start[exec_start.index("--identity") + 1] == command
        assert cp["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_is_clean(tmp_path):
    """systemd-analyze checks that ExecStart exists, so point it at this venv's pickcell."""
    exe = Path(pickcell_cmd()[0]).parent / "pickcell"
    if not exe.exists():
        pytest.skip(f"{exe} not installed")
    copies = []
    for unit in UNITS:
        p = tmp_path / unit.name
        p.write_text(unit.read_text().replace("/opt/pickcell/.venv/bin/pickcell", str(exe)))
        copies.append(str(p))
    res = subprocess.run(["systemd-analyze", "verify", *copies], capture_output=True, text=True, timeout=60)
    ours = [line for line in (res.stdout + res.stderr).splitlines() if str(tmp_path) in line]
    assert res.returncode == 0 and ours == [], res.stdout + res.stderr
