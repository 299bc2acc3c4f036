#!/bin/sh
# A certificate authority for one fleet and a certificate for each of its nodes, for openlamp's Zenoh
# link with mutual TLS (docs/live_security.md). Needs only openssl (1.1.1 or 3.x).
#
#   make_certificates.sh OUT SUBJECT_ALT_NAME LISTENER [NODE ...]
#   make_certificates.sh fleet-tls IP:10.0.0.1 base a b c operator
#
# LISTENER (the first node: the base) gets SUBJECT_ALT_NAME, the address the others dial: IP:10.0.0.1,
# DNS:base.local, or both (IP:10.0.0.1,DNS:base.local). Every node gets OUT/NODE/ca.pem, node.pem and
# node-key.pem, the three files its /etc/openlamp/tls/ holds. OUT/ca-key.pem signs them: keep it off
# the robots and the base (on the laptop that makes certificates, or offline). To add robots to the
# same CA, run it again with the same arguments and the new names at the end: the nodes that have a
# certificate keep it.
set -eu

if [ "$#" -lt 3 ]; then
    echo "usage: $0 OUT SUBJECT_ALT_NAME LISTENER [NODE ...]  (e.g. $0 fleet-tls IP:10.0.0.1 base a b)" >&2
    exit 2
fi
out=$1
listener_names=$2
shift 2
umask 077
mkdir -p "$out"

if [ ! -f "$out/ca.pem" ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 -days 3650 \
        -keyout "$out/ca-key.pem" -out "$out/ca.pem" -subj "/CN=openlamp fleet CA" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        2>/dev/null
    echo "made the CA: $out/ca.pem (its key $out/ca-key.pem never leaves this machine)"
fi

first=1
for node in "$@"; do
    names="DNS:$node"
    if [ "$first" = 1 ]; then names="$listener_names,DNS:$node"; fi
    first=0
    dir="$out/$node"
    if [ -f "$dir/node.pem" ]; then
        echo "$node: kept the certificate it has ($dir/node.pem)"
        continue
    fi
    mkdir -p "$dir"
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
        -keyout "$dir/node-key.pem" -out "$dir/node.csr" -subj "/CN=$node" 2>/dev/null
    printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=$names" > "$dir/node.ext"
    openssl x509 -req -in "$dir/node.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
        -sha256 -days 825 -extfile "$dir/node.ext" -out "$dir/node.pem" 2>/dev/null
    rm -f "$dir/node.csr" "$dir/node.ext"
    cp "$out/ca.pem" "$dir/ca.pem"
    chmod 600 "$dir/node-key.pem"
    chmod 644 "$dir/node.pem" "$dir/ca.pem"
    echo "$node: $dir/ (ca.pem, node.pem, node-key.pem; subjectAltName $names)"
done
