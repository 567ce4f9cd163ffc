#!/usr/bin/env bash
# Make the certificates of one cell (or of the plant router): a CA, the router's certificate and
# one client certificate per agent identity. EC P-256 keys in PKCS8 PEM (what zenoh 1.10 loads).
#
#   deploy/make-certs.sh --out DIR --cell CELL_ID [--ca CA_DIR] [--host NAME_OR_IP]...
#                        [--identities "vision robot amr monitor operator record ros2"] [--days N]
#
# Writes into DIR:
#   ca.pem                   the CA certificate (every router and agent trusts it)
#   router.pem, router.key   the router: CN router.CELL_ID, SAN DNS:localhost, IP:127.0.0.1 and each
#                            --host; EKU serverAuth (its listener) + clientAuth (its link to a plant router)
#   NAME.pem, NAME.key       one per identity: CN NAME.CELL_ID, EKU clientAuth
# The CA key stays in CA_DIR (default: DIR itself, as ca.key). For several cells of one plant, make
# the CA once and pass the same --ca to every cell: cells then trust each other's routers, and the
# access control (by CN, which carries the cell id) keeps every identity inside its own cell.
# An existing CA in CA_DIR is reused; existing certificates in DIR are replaced. Keys are mode 0600.
set -euo pipefail

usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 2; }
die() { echo "make-certs: error: $*" >&2; exit 2; }

out="" cell="" ca_dir="" days=825 identities="vision robot amr monitor operator record ros2"
hosts=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --out) out="${2:?}"; shift 2 ;;
        --cell) cell="${2:?}"; shift 2 ;;
        --ca) ca_dir="${2:?}"; shift 2 ;;
        --host) hosts+=("${2:?}"); shift 2 ;;
        --identities) identities="${2?}"; shift 2 ;;
        --days) days="${2:?}"; shift 2 ;;
        -h|--help) usage ;;
        *) die "unknown argument '$1' (see --help)" ;;
    esac
done
[[ -n "$out" && -n "$cell" ]] || usage
[[ "$cell" =~ ^[A-Za-z0-9_.-]+$ ]] || die "invalid cell id '$cell': use letters, digits, '-', '_' or '.'"
[[ "$days" =~ ^[0-9]+$ ]] || die "--days must be a number of days, got '$days'"
command -v openssl >/dev/null || die "openssl not found (apt-get install openssl)"
for name in $identities; do
    [[ "$name" =~ ^[a-z0-9_-]+$ ]] || die "invalid identity '$name': use lower-case letters, digits, '-' or '_'"
    [[ "$name" != router && "$name" != ca ]] || die "identity '$name' is reserved"
done
ca_dir="${ca_dir:-$out}"
umask 077
mkdir -p "$out" "$ca_dir"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

new_key() {  # genpkey writes PKCS8 ("BEGIN PRIVATE KEY"), which zenoh's rustls loader needs
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
    chmod 600 "$1"
}

if [[ ! -f "$ca_dir/ca.pem" ]]; then
    [[ ! -f "$ca_dir/ca.key" ]] || die "$ca_dir/ca.key exists without ca.pem; remove it or restore ca.pem"
    new_key "$ca_dir/ca.key"
    openssl req -new -x509 -key "$ca_dir/ca.key" -sha256 -days "$((days * 4))" \
        -subj "/O=pickcell/CN=pickcell CA $cell" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$ca_dir/ca.pem"
    chmod 644 "$ca_dir/ca.pem"
    echo "make-certs: new CA $ca_dir/ca.pem" >&2
fi
[[ -f "$ca_dir/ca.key" ]] || die "$ca_dir/ca.pem has no ca.key beside it: cannot sign"
if [[ "$(cd "$ca_dir" && pwd)" != "$(cd "$out" && pwd)" ]]; then
    cp "$ca_dir/ca.pem" "$out/ca.pem"
    chmod 644 "$out/ca.pem"
fi

# sign NAME CN EKU [SAN]: NAME.key + NAME.pem in $out, signed by the CA
sign() {
    local name="$1" cn="$2" eku="$3" san="${4:-}"
    new_key "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "/O=pickcell/CN=$cn" -out "$tmp/$name.csr"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$eku"
        echo "subjectKeyIdentifier=hash"
        echo "authorityKeyIdentifier=keyid"
        [[ -z "$san" ]] || echo "subjectAltName=$san"
    } >"$tmp/$name.ext"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$ca_dir/ca.pem" -CAkey "$ca_dir/ca.key" \
        -set_serial "0x$(openssl rand -hex 16)" -days "$days" -sha256 \
        -extfile "$tmp/$name.ext" -out "$out/$name.pem" 2>/dev/null
    chmod 644 "$out/$name.pem"
    echo "make-certs: $out/$name.pem  CN=$cn  $eku${san:+  $san}" >&2
}

san="DNS:localhost,IP:127.0.0.1"
for h in "${hosts[@]}"; do
    if [[ "$h" =~ ^[0-9]+(\.[0-9]+){3}$ || "$h" == *:* ]]; then
        san="$san,IP:$h"
    elif [[ "$h" =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then
        san="$san,DNS:$h"
    else
        die "invalid --host '$h': give a DNS name or an IP address"
    fi
done
sign router "router.$cell" "serverAuth,clientAuth" "$san"
for name in $identities; do
    sign "$name" "$name.$cell" "clientAuth"
done
