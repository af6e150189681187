#!/bin/sh
# Make a throw-away certificate authority plus certificates for trying TLS and mutual TLS on one machine.
#
#   examples/zenoh/make_test_certs.sh OUT_DIR [CLIENT_CN ...]
#
# Writes OUT_DIR/ca.pem, OUT_DIR/daemon.pem + daemon.key (CN=robot-daemon, valid for localhost and 127.0.0.1,
# the listening side) and OUT_DIR/<CN>.pem + <CN>.key for each client common name (default: tracker1).
# The CA key is deleted at the end, so nothing else can ever be signed with it. Keys are P-256, valid 30 days.
# For a real deployment run your own CA (or your organisation's) and keep its key offline; see docs/security.md.
set -eu

out=${1:?usage: make_test_certs.sh OUT_DIR [CLIENT_CN ...]}
shift
[ "$#" -gt 0 ] || set -- tracker1
mkdir -p "$out"
umask 077

ec="-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes"
openssl req -x509 $ec -keyout "$out/ca.key" -out "$out/ca.pem" -days 30 -subj "/CN=gaze-robot test CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

sign() {  # sign NAME CN EXTENSIONS
    openssl req $ec -keyout "$out/$1.key" -out "$out/$1.csr" -subj "/CN=$2" 2>/dev/null
    printf '%s\n' "$3" > "$out/$1.ext"
    openssl x509 -req -in "$out/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial -days 30 \
        -extfile "$out/$1.ext" -out "$out/$1.pem" 2>/dev/null
    rm -f "$out/$1.csr" "$out/$1.ext"
}

sign daemon robot-daemon "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:localhost,IP:127.0.0.1"

for cn in "$@"; do
    sign "$cn" "$cn" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
done

rm -f "$out/ca.key" "$out/ca.srl"
chmod 644 "$out"/*.pem
