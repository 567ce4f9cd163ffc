"""Mutual-TLS settings for agents: `--tls DIR --identity NAME` onto `[zenoh.tls]`.

A certificate directory made by `deploy/make-certs.sh` holds `ca.pem` and, per identity NAME
(vision, robot, amr, monitor), `NAME.pem` and `NAME.key` whose CN is `NAME.<cell_id>`; the cell
router grants each CN only its role's key expressions (docs/deploy.md). Every agent command calls
`bus_config` (or `open_bus`) with its `--connect`, `--tls` and `--identity` options.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from schemas.config import TlsConfig, ZenohConfig
from schemas.errors import ConfigError

if TYPE_CHECKING:
    from schemas.bus import ZenohBus

log = logging.getLogger(__name__)

ENCRYPTED_SCHEMES = ("tls/", "quic/")


def tls_from_dir(directory: str | Path, identity: str) -> TlsConfig:
    """`DIR/ca.pem`, `DIR/<identity>.pem`, `DIR/<identity>.key` as a mutual-TLS `TlsConfig`.

    Raises ConfigError naming the first missing file.
    """
    d = Path(directory).expanduser()
    if not identity or "/" in identity or identity.startswith("."):
        raise ConfigError(f"invalid --identity {identity!r}: give a name such as vision, robot, amr, monitor")
    files = {"ca": d / "ca.pem", "cert": d / f"{identity}.pem", "key": d / f"{identity}.key"}
    for what, p in files.items():
        if not p.is_file():
            raise ConfigError(f"TLS {what} file not found: {p} (make it with deploy/make-certs.sh)")
    return TlsConfig(root_ca_certificate=str(files["ca"].resolve()),
                     connect_certificate=str(files["cert"].resolve()),
                     connect_private_key=str(files["key"].resolve()),
                     enable_mtls=True, verify_name_on_connect=True)


def bus_config(zcfg: ZenohConfig, *, connect: Sequence[str] | None = None,
               tls_dir: str | Path | None = None, identity: str | None = None) -> ZenohConfig:
    """The `[zenoh]` section with the CLI's overrides applied.

    - `connect` (the `--connect` options) replaces `[zenoh].connect` when non-empty;
    - `tls_dir` + `identity` (`--tls DIR --identity NAME`) replace `[zenoh.tls]`;
    - when TLS is configured (either way) every connect endpoint must be `tls/` (or `quic/`):
      a `tcp/` endpoint would silently bypass the certificates.

    Raises ConfigError for a missing file, `--tls` without `--identity` (or the reverse), or an
    unencrypted endpoint with TLS.
    """
    update: dict[str, object] = {}
    if connect:
        update["connect"] = tuple(connect)
    if (tls_dir is None) != (identity is None):
        raise ConfigError("--tls DIR and --identity NAME go together (e.g. --tls /etc/pickcell/tls --identity vision)")
    if tls_dir is not None and identity is not None:
        update["tls"] = tls_from_dir(tls_dir, identity)
    out = zcfg.model_copy(update=update) if update else zcfg
    if out.tls is not None:
        plain = [e for e in out.connect if not e.startswith(ENCRYPTED_SCHEMES)]
        if plain:
            raise ConfigError(f"TLS is configured but connect endpoint {plain[0]!r} is not encrypted: "
                              "use tls/HOST:PORT (e.g. tls/localhost:7447)")
        if out.mode != "client":
            log.warning("zenoh mode %r with TLS: peers bypass the router's access control; use mode client",
                        out.mode)
    return out


def open_bus(zcfg: ZenohConfig, *, connect: Sequence[str] | None = None, tls_dir: str | Path | None = None,
             identity: str | None = None, open_timeout_ms: int = 10_000) -> ZenohBus:
    """`ZenohBus.from_config(bus_config(...))`: the one call an agent needs to join the bus."""
    from schemas.bus import ZenohBus

    return ZenohBus.from_config(bus_config(zcfg, connect=connect, tls_dir=tls_dir, identity=identity),
                                open_timeout_ms=open_timeout_ms)
