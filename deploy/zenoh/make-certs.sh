#!/usr/bin/env bash
# Make a site's certificates for Zenoh over TLS with client certificates (mTLS).
#
#   deploy/zenoh/make-certs.sh DIR ROUTER_NAMES CLIENT_CN...
#
#   DIR           where the files go (created); ca.pem/ca.key are made once and reused
#   ROUTER_NAMES  comma-separated names and IP addresses clients use to reach the router,
#                 e.g. router.pit.example,10.20.0.5 (the first is also its CN)
#   CLIENT_CN     one certificate per client; the CN is the identity the router's access
#                 control matches: dispatcher-1, truck-7, dashboard, operator, ...
#                 @FILE reads CNs from FILE, one a line: the identities `pitdispatch acl
#                 --names FILE` writes for a site (one certificate per truck of its fleet)
#
# Writes ca.pem + ca.key (keep ca.key offline), router.pem + router.key, and CN.pem + CN.key
# for each client. EC P-256 keys, valid 825 days. Needs openssl.
set -euo pipefail
if [ $# -lt 2 ]; then
    sed -n '3,15p' "$0" >&2
    exit 2
fi
dir=$1 names=$2
shift 2
cns=()
for arg in "$@"; do
    if [[ $arg == @* ]]; then
        while IFS= read -r line || [ -n "$line" ]; do
            [ -n "$line" ] && cns+=("$line")
        done < "${arg#@}"
    else
        cns+=("$arg")
    fi
done
set -- "${cns[@]}"
mkdir -p "$dir"
cd "$dir"
umask 077
days=825
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

if [ ! -f ca.pem ]; then
    key ca.key
    openssl req -x509 -new -key ca.key -days "$days" -subj "/CN=pitdispatch site CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem
fi

sign() {  # sign NAME CN EXTENSIONS
    key "$1.key"
    openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
        -extfile <(printf '%s\n' "$3") -out "$1.pem" 2>/dev/null
    rm -f "$1.csr"
}

san=""
IFS=, read -r -a list <<< "$names"
for n in "${list[@]}"; do
    if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
sign router "${list[0]}" "basicConstraints=CA:FALSE
subjectAltName=${san%,}
extendedKeyUsage=serverAuth"

for cn in "$@"; do
    [[ $cn =~ ^[A-Za-z0-9][A-Za-z0-9_.:-]*$ ]] || { echo "not an identity: '$cn'" >&2; exit 2; }
    sign "$cn" "$cn" "basicConstraints=CA:FALSE
extendedKeyUsage=clientAuth"
done
chmod 644 ./*.pem
echo "certificates in $(pwd): ca.pem, router.pem/.key${*:+, $(printf '%s.pem/.key ' "$@")}"
