#!/usr/bin/env bash
# Make the certificates of the secure Zenoh profile (docker compose --profile secure): one private CA and one
# certificate + key per Zenoh identity. Offline, openssl only.
#
#   deploy/make-certs.sh [--force] [DIR]  DIR defaults to deploy/certs (gitignored); --force: new CA, new identities
#
# Layout written (every identity directory holds exactly what that container mounts read-only at /certs):
#
#   DIR/ca/ca.crt, DIR/ca/ca.key          the CA; ca.key signs and is never mounted anywhere
#   DIR/<name>/ca.crt                     a copy of the CA certificate (the trust root)
#   DIR/<name>/service.crt, service.key   the identity of <name>
#   DIR/<name>/sans                       the SANs it was issued with (to notice a change on the next run)
#
# <name> is zenoh-router, twin, render, evaluator, fusion, executor, control, perception. The certificate's common name (CN) is
# that name: it is what the router's access-control policy (deploy/zenoh/router-secure.json5, cert_common_names)
# matches, so a service's permissions follow the certificate it holds. Render replicas share the render identity,
# evaluator workers the evaluator identity. Subject alternative names: the compose hostnames (DNS:zenoh,
# DNS:zenoh-secure for the router; DNS:<name>, DNS:<name>-secure for a service), plus DNS:localhost and
# IP:127.0.0.1. Clients check the router's name against its SANs (verify_name_on_connect), so a router that
# other hosts reach under another name needs that name too:
#
#   AG_ROUTER_SANS="DNS:router.lab.example,IP:10.0.0.5" deploy/make-certs.sh
#
# Idempotent: an existing CA is kept; an existing identity is kept while it verifies against the CA, has the
# requested SANs and is valid for at least 30 more days; otherwise it is issued again. Pass --force to make a new
# CA and new identities (the old ones stop being trusted). AG_CERT_DAYS sets the validity (default 825 days).
#
# Permissions: DIR is 0700 and the CA directory 0700 (ca.key 0600), so no other user of this host reaches any key.
# The identity directories are 0755 and their keys 0644 so that the services' unprivileged user inside the
# containers (uid 10001, deploy/Dockerfile) can read the key through the bind mount; a container sees only its own
# directory. When you copy an identity directory to another host, keep its key readable only by the service's user.
set -euo pipefail

usage() {
    sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
}

FORCE=0
DIR=""
for arg in "$@"; do
    case "$arg" in
        -h | --help) usage; exit 0 ;;
        --force) FORCE=1 ;;
        -*) echo "make-certs.sh: unknown option $arg" >&2; usage >&2; exit 2 ;;
        *)
            if [[ -n "$DIR" ]]; then
                echo "make-certs.sh: one directory only (got $DIR and $arg)" >&2
                exit 2
            fi
            DIR="$arg"
            ;;
    esac
done

if ! command -v openssl >/dev/null 2>&1; then
    echo "make-certs.sh: openssl not found (Debian/Ubuntu: apt-get install -y openssl)" >&2
    exit 1
fi

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
DIR="${DIR:-$HERE/certs}"
DAYS="${AG_CERT_DAYS:-825}"
RENEW_BEFORE_S=$((30 * 24 * 3600))
if ! [[ "$DAYS" =~ ^[0-9]+$ ]] || ((DAYS < 31)); then
    echo "make-certs.sh: AG_CERT_DAYS must be a whole number of days, at least 31 (got '$DAYS')" >&2
    exit 2
fi
EXTRA_ROUTER_SANS="${AG_ROUTER_SANS:-}"
if [[ -n "$EXTRA_ROUTER_SANS" ]] && ! [[ "$EXTRA_ROUTER_SANS" =~ ^((DNS|IP):[A-Za-z0-9.:*-]+)(,(DNS|IP):[A-Za-z0-9.:*-]+)*$ ]]; then
    echo "make-certs.sh: AG_ROUTER_SANS must look like 'DNS:name,IP:10.0.0.5' (got '$EXTRA_ROUTER_SANS')" >&2
    exit 2
fi

SERVICES=(twin render evaluator fusion executor control perception)

umask 077
mkdir -p "$DIR"
chmod 0700 "$DIR"
DIR="$(cd "$DIR" && pwd)"
CA_DIR="$DIR/ca"

if ((FORCE)); then
    rm -rf "$CA_DIR" "$DIR/zenoh-router"
    for name in "${SERVICES[@]}"; do rm -rf "${DIR:?}/$name"; done
fi

# ------------------------------------------------------------------------------------------------ the CA
if [[ -s "$CA_DIR/ca.crt" && -s "$CA_DIR/ca.key" ]]; then
    echo "CA: kept $CA_DIR/ca.crt"
else
    mkdir -p "$CA_DIR"
    chmod 0700 "$CA_DIR"
    # EC P-256: rustls (Zenoh's TLS) accepts it, and it is fast to make. The CA is valid for 10 years; the
    # identities it signs for AG_CERT_DAYS.
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$CA_DIR/ca.key" 2>/dev/null
    openssl req -x509 -new -key "$CA_DIR/ca.key" -sha256 -days 3650 \
        -subj "/O=AntiGrounding/CN=AntiGrounding Zenoh CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out "$CA_DIR/ca.crt"
    chmod 0600 "$CA_DIR/ca.key"
    chmod 0644 "$CA_DIR/ca.crt"
    echo "CA: made $CA_DIR/ca.crt"
fi

# ----------------------------------------------------------------------------------------- one identity
sans_of() {
    local name="$1"
    if [[ "$name" == zenoh-router ]]; then
        echo "DNS:zenoh,DNS:zenoh-secure,DNS:zenoh-router,DNS:localhost,IP:127.0.0.1,IP:::1${EXTRA_ROUTER_SANS:+,$EXTRA_ROUTER_SANS}"
    else
        echo "DNS:$name,DNS:$name-secure,DNS:localhost,IP:127.0.0.1"
    fi
}

current() {
    # 0 when DIR/<name> holds a certificate of the CA with the wanted SANs, valid for 30 more days.
    local out="$1" sans="$2"
    [[ -s "$out/service.crt" && -s "$out/service.key" && -s "$out/ca.crt" && -s "$out/sans" ]] || return 1
    [[ "$(cat "$out/sans")" == "$sans" ]] || return 1
    cmp -s "$out/ca.crt" "$CA_DIR/ca.crt" || return 1
    openssl verify -CAfile "$CA_DIR/ca.crt" "$out/service.crt" >/dev/null 2>&1 || return 1
    openssl x509 -in "$out/service.crt" -noout -checkend "$RENEW_BEFORE_S" >/dev/null 2>&1 || return 1
    # The key must be the certificate's key (a half-written earlier run leaves them apart).
    [[ "$(openssl x509 -in "$out/service.crt" -noout -pubkey)" == "$(openssl pkey -in "$out/service.key" -pubout)" ]]
}

issue() {
    local name="$1"
    local out="$DIR/$name" sans
    sans="$(sans_of "$name")"
    if current "$out" "$sans"; then
        echo "$name: kept $out/service.crt"
        return
    fi
    mkdir -p "$out"
    local tmp
    tmp="$(mktemp -d "$DIR/.tmp-$name.XXXXXX")"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$tmp/service.key" 2>/dev/null
    openssl req -new -key "$tmp/service.key" -subj "/O=AntiGrounding/CN=$name" -out "$tmp/service.csr"
    cat >"$tmp/ext.cnf" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EOF
    openssl x509 -req -in "$tmp/service.csr" -CA "$CA_DIR/ca.crt" -CAkey "$CA_DIR/ca.key" \
        -CAcreateserial -CAserial "$CA_DIR/ca.srl" -sha256 -days "$DAYS" \
        -extfile "$tmp/ext.cnf" -out "$tmp/service.crt" 2>/dev/null
    cp "$CA_DIR/ca.crt" "$tmp/ca.crt"
    echo "$sans" >"$tmp/sans"
    # Readable by the container's unprivileged user through the bind mount; DIR (0700) keeps other host users out.
    chmod 0644 "$tmp/service.key" "$tmp/service.crt" "$tmp/ca.crt" "$tmp/sans"
    # Move the finished files into place together so a failed run never leaves a key beside another's cert.
    mv -f "$tmp/service.key" "$tmp/service.crt" "$tmp/ca.crt" "$tmp/sans" "$out/"
    rm -rf "$tmp"
    chmod 0755 "$out"
    echo "$name: made $out/service.crt ($sans)"
}

issue zenoh-router
for name in "${SERVICES[@]}"; do
    issue "$name"
done
echo "certificates in $DIR (CA key: $CA_DIR/ca.key; keep it off the service hosts)"
