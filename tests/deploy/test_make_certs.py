"""deploy/make-certs.sh: what it writes (checked with `cryptography`) and how it fails."""

from __future__ import annotations

import ipaddress
import stat
import subprocess

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tests.deploy.conftest import CELL, MAKE_CERTS, make_certs, needs_openssl

pytestmark = needs_openssl


def cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def cn(c: x509.Certificate) -> str:
    return c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def test_certificates_of_a_cell(certs):
    d = certs["cell1"]
    ca = cert(d / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ("router", "vision", "robot", "amr", "monitor", "operator"):
        c = cert(d / f"{name}.pem")
        assert cn(c) == f"{name}.{CELL}"
        assert c.issuer == ca.subject
        c.verify_directly_issued_by(ca)
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in eku
        assert (ExtendedKeyUsageOID.SERVER_AUTH in eku) == (name == "router")
        key_pem = (d / f"{name}.key").read_bytes()
        assert key_pem.startswith(b"-----BEGIN PRIVATE KEY-----")  # PKCS8, what zenoh loads
        key = load_pem_private_key(key_pem, None)
        assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
        assert key.public_key() == c.public_key()
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600
    san = cert(d / "router.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert ipaddress.ip_address("127.0.0.1") in san.get_values_for_type(x509.IPAddress)


def test_shared_ca_and_extra_hosts(tmp_path):
    ca_dir = tmp_path / "ca"
    a = make_certs(tmp_path / "a", "a", "--ca", str(ca_dir), "--host", "cellpc-a.plant", "--host", "10.1.2.3",
                   "--identities", "vision")
    b = make_certs(tmp_path / "b", "b", "--ca", str(ca_dir), "--identities", "")
    assert (ca_dir / "ca.key").exists() and not (a / "ca.key").exists()  # the CA key stays in --ca
    assert (a / "ca.pem").read_bytes() == (b / "ca.pem").read_bytes() == (ca_dir / "ca.pem").read_bytes()
    san = cert(a / "router.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "cellpc-a.plant" in san.get_values_for_type(x509.DNSName)
    assert ipaddress.ip_address("10.1.2.3") in san.get_values_for_type(x509.IPAddress)
    assert sorted(p.name for p in b.iterdir()) == ["ca.pem", "router.key", "router.pem"]
    cert(b / "router.pem").verify_directly_issued_by(cert(ca_dir / "ca.pem"))


@pytest.mark.parametrize("args,match", [
    (["--cell", "x/y"], "invalid cell id"),
    (["--cell", "c", "--identities", "Vision"], "invalid identity"),
    (["--cell", "c", "--identities", "router"], "reserved"),
    (["--cell", "c", "--host", "bad host!"], "invalid --host"),
    (["--cell", "c", "--bogus"], "unknown argument"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, args, match):
    res = subprocess.run(["bash", str(MAKE_CERTS), "--out", str(tmp_path / "o"), *args], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2
    assert match in res.stderr
