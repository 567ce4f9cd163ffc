"""Fixtures of the deploy tests: certificates made by the real deploy/make-certs.sh, routers
started with `pickcell router --zenoh-config` from `pickcell deploy ...` output."""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port, pickcell_cmd, port_open, stop_process, wait_for

MAKE_CERTS = REPO / "deploy" / "make-certs.sh"
CELL = "cell-1"

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="deploy/make-certs.sh needs openssl")


def make_certs(out: Path, cell: str, *extra: str) -> Path:
    subprocess.run(["bash", str(MAKE_CERTS), "--out", str(out), "--cell", cell, *extra], check=True,
                   capture_output=True, timeout=60)
    return out


def render(args: list[str], path: Path) -> Path:
    res = subprocess.run([*pickcell_cmd(), "deploy", *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    if res.returncode != 0:
        raise AssertionError(f"pickcell deploy {' '.join(args)} failed: {res.stderr}")
    path.write_text(res.stdout)
    return path


class Routers:
    """Starts `pickcell router --zenoh-config FILE` children; stops them all at teardown."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, config: Path, port: int, log: Path | None = None, rust_log: str | None = None) -> subprocess.Popen:
        """With `log`, the router's stdout (where zenoh's own log goes, `rust_log` its RUST_LOG) and
        stderr go to that file."""
        env = {**os.environ, **({"RUST_LOG": rust_log} if rust_log else {})}
        out = log.open("wb") if log is not None else None
        try:
            proc = subprocess.Popen([*pickcell_cmd(), "router", "--zenoh-config", str(config)], cwd=REPO,
                                    stdout=out or subprocess.DEVNULL, stderr=out or subprocess.PIPE, env=env)
        finally:
            if out is not None:
                out.close()  # the child holds its own descriptor
        self.procs.append(proc)
        wait_for(lambda: port_open("127.0.0.1", port) or proc.poll() is not None, 20, what="router port")
        if proc.poll() is not None:
            why = (log.read_text(errors="replace") if log is not None
                   else proc.stderr.read().decode() if proc.stderr else "")
            raise AssertionError(f"router exited: {why}")
        return proc

    def stop_all(self) -> None:
        for p in self.procs:
            stop_process(p)


@pytest.fixture(scope="package")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """cell-1's certificates, a cell-2 set signed by the same CA, and a rogue CA's set."""
    if shutil.which("openssl") is None:
        pytest.skip("deploy/make-certs.sh needs openssl")
    root = tmp_path_factory.mktemp("certs")
    cell1 = make_certs(root / CELL, CELL, "--host", "127.0.0.1")
    cell2 = make_certs(root / "cell-2", "cell-2", "--ca", str(cell1), "--identities", "robot operator")
    rogue = make_certs(root / "rogue", CELL)  # a different CA, same CNs
    return {"cell1": cell1, "cell2": cell2, "rogue": rogue, "root": root}


@pytest.fixture(scope="package")
def routers() -> Iterator[Routers]:
    r = Routers()
    try:
        yield r
    finally:
        r.stop_all()


@pytest.fixture(scope="package")
def cell_router(certs: dict[str, Path], routers: Routers) -> str:
    """cell-1's router from the deploy config (mutual TLS + ACL) on a free port; its tls/ endpoint."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    conf = render(["router-config", "--cell", CELL, "--certs", str(certs["cell1"]), "--listen", endpoint],
                  certs["root"] / "router.json5")
    routers.start(conf, port)
    return endpoint




#: The router's log of every access-control decision (what tests/deploy/test_security.py reads).
ACL_TRACE = "zenoh::net::routing::interceptor::access_control=trace"


@pytest.fixture(scope="package")
def traced_cell_router(certs: dict[str, Path], routers: Routers) -> tuple[str, Path]:
    """A second cell-1 router like `cell_router`, logging its access-control decisions (trace) to
    a file: (its tls/ endpoint, the log file). Shows that the router, not a client, refused."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    conf = render(["router-config", "--cell", CELL, "--certs", str(certs["cell1"]), "--listen", endpoint],
                  certs["root"] / "router-traced.json5")
    log = certs["root"] / "router-traced.log"
    routers.start(conf, port, log=log, rust_log=ACL_TRACE)
    return endpoint, log
