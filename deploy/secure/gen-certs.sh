#!/bin/sh
# Generate a throwaway certificate authority, a server certificate and one client
# certificate per role, for the TLS / mTLS deploy example in this directory.
#
#   deploy/secure/gen-certs.sh OUT_DIR [SERVER_NAME ...]
#
# OUT_DIR receives ca.pem + ca.key, server.pem + server.key (subject alternative
# names: every SERVER_NAME given, default "localhost" and "127.0.0.1") and
# <name>.pem + <name>.key for each client in $CLIENTS (default: the roles of
# router.json5: admin agent-1 feedback-1 planner-1). A client
# certificate's common name is its file name, which is what `cert_common_names`
# in the access-control subjects matches when mTLS is on.
#
# Keys are EC P-256 in PKCS#8 PEM (what rustls, Zenoh's TLS stack, reads). The
# certificates are good for $DAYS days (default 825). This is for tests and
# trials: for production, have your own CA sign the server and client CSRs and
# keep ca.key off the machines (see README.md).
set -eu

if [ $# -lt 1 ]; then
    echo "usage: $0 OUT_DIR [SERVER_NAME ...]" >&2
    exit 2
fi
command -v openssl >/dev/null 2>&1 || { echo "$0: openssl not found on PATH" >&2; exit 1; }

out=$1
shift
[ $# -gt 0 ] || set -- localhost 127.0.0.1
days=${DAYS:-825}
clients=${CLIENTS:-"admin agent-1 feedback-1 planner-1"}

mkdir -p "$out"
umask 077

# Subject alternative names: IP literals as IP:, everything else as DNS:.
san=""
for name in "$@"; do
    case $name in
        *[!0-9.]*) entry="DNS:$name" ;;
        *) entry="IP:$name" ;;
    esac
    san="${san:+$san,}$entry"
done

newkey() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

# Sign CSR $1 with the CA into certificate $2 using extensions file $3.
sign() {
    openssl x509 -req -in "$1" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -days "$days" -sha256 -extfile "$3" -out "$2" 2>/dev/null
}

ext=$(mktemp)
csr=$(mktemp)
trap 'rm -f "$ext" "$csr" "$out/ca.srl"' EXIT

newkey "$out/ca.key"
openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" \
    -subj "/CN=fnc-service test CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"

newkey "$out/server.key"
openssl req -new -key "$out/server.key" -subj "/CN=$1" -out "$csr"
cat >"$ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EOF
sign "$csr" "$out/server.pem" "$ext"

for name in $clients; do
    newkey "$out/$name.key"
    openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$csr"
    cat >"$ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$name
EOF
    sign "$csr" "$out/$name.pem" "$ext"
done

chmod 644 "$out"/*.pem
echo "certificates written to $out: ca.pem server.pem $(echo "$clients" | sed 's/\([^ ]*\)/\1.pem/g')"
