#!/bin/sh
# A lab CA and one certificate per host for zenoh's mutual TLS (deploy/lab/zenoh-*-tls.json5).
#
#   deploy/lab/make-certs.sh [OUT_DIR] [NAME=ADDRESS ...]
#
# OUT_DIR defaults to deploy/lab/certs (never commit it: the .key files are secrets). Hosts default
# to the three lab PCs: simulator-pc=10.10.0.10 control-pc=10.10.0.20 recording-pc=10.10.0.30.
# Each host gets NAME.key (PKCS#8, EC P-256) and NAME.pem signed by the CA (ca.pem, ca.key) with
# CN = NAME (what the access-control subjects match, cert_common_names) and the subject
# alternative names DNS:NAME and IP:ADDRESS (what the connecting router verifies, since the
# configs connect to tls/<ADDRESS>:7447 with verify_name_on_connect). Existing files are kept:
# delete OUT_DIR to start over. Needs openssl >= 1.1.1.
set -eu
OUT=${1:-deploy/lab/certs}
[ $# -gt 0 ] && shift
[ $# -eq 0 ] && set -- simulator-pc=10.10.0.10 control-pc=10.10.0.20 recording-pc=10.10.0.30
mkdir -p "$OUT"
chmod 700 "$OUT"
DAYS_CA=3650
DAYS_HOST=825
if [ ! -f "$OUT/ca.pem" ]; then
  openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
    -keyout "$OUT/ca.key" -out "$OUT/ca.pem" -days "$DAYS_CA" -subj "/CN=ecopilot-lab-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
  chmod 600 "$OUT/ca.key"
fi
for spec in "$@"; do
  name=${spec%%=*}
  addr=${spec#*=}
  case "$name" in ''|*[!A-Za-z0-9.-]*) echo "make-certs.sh: host name '$name' must be [A-Za-z0-9.-]" >&2; exit 2;; esac
  [ "$addr" = "$spec" ] && { echo "make-certs.sh: '$spec' is not NAME=ADDRESS" >&2; exit 2; }
  [ -f "$OUT/$name.pem" ] && continue
  ext="$OUT/$name.ext"
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature,keyEncipherment" \
    "extendedKeyUsage=serverAuth,clientAuth" "subjectAltName=DNS:$name,IP:$addr" > "$ext"
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -sha256 \
    -keyout "$OUT/$name.key" -out "$OUT/$name.csr" -subj "/CN=$name" 2>/dev/null
  openssl x509 -req -in "$OUT/$name.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca.key" -CAcreateserial \
    -out "$OUT/$name.pem" -days "$DAYS_HOST" -sha256 -extfile "$ext" 2>/dev/null
  chmod 600 "$OUT/$name.key"
  rm -f "$OUT/$name.csr" "$ext"
  echo "$OUT/$name.pem  CN=$name  SAN=DNS:$name,IP:$addr"
done
