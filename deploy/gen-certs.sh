#!/usr/bin/env bash
# Make what the secured router (router-secure.json5) needs, with openssl:
#   ca.pem, ca.key        a certificate authority of your own (keep ca.key private)
#   router.pem, router.key the router's TLS certificate (names: router, localhost, 127.0.0.1,
#                          and every NAME given) and its private key
#   credentials.txt       user:password of each role, for the router (keep private)
#   secure.env            the same passwords as BHER_PASSWORD_<ROLE>=..., for docker compose
#
# usage: deploy/gen-certs.sh [OUT_DIR] [NAME ...]
#   OUT_DIR defaults to deploy/certs (git-ignored). A NAME is another host name or IP address
#   by which clients reach the router, e.g. the first machine of a two-machine cluster.
# It refuses to overwrite an existing CA: delete OUT_DIR to start again.
set -euo pipefail
out=${1:-$(dirname "$0")/certs}
shift || true
days=${BHER_CERT_DAYS:-825}
roles=(learner replay actor evaluator monitor)

mkdir -p "$out"
cd "$out"
if [[ -e ca.pem ]]; then
  echo "gen-certs.sh: $PWD/ca.pem exists; remove $PWD to make new certificates" >&2
  exit 1
fi
umask 077

san="DNS:router,DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
  if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
done

openssl req -x509 -newkey rsa:3072 -sha256 -nodes -days "$days" \
  -keyout ca.key -out ca.pem -subj "/CN=bher-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  2>/dev/null
openssl req -newkey rsa:3072 -sha256 -nodes -keyout router.key -out router.csr \
  -subj "/CN=router" 2>/dev/null
cat > router.ext <<EXT
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth
subjectAltName=$san
EXT
openssl x509 -req -sha256 -days "$days" -in router.csr -CA ca.pem -CAkey ca.key \
  -CAcreateserial -out router.pem -extfile router.ext 2>/dev/null
rm -f router.csr router.ext ca.srl

: > credentials.txt
: > secure.env
for role in "${roles[@]}"; do
  pw=$(openssl rand -hex 16)
  echo "$role:$pw" >> credentials.txt
  echo "BHER_PASSWORD_${role^^}=$pw" >> secure.env
done
chmod 644 ca.pem router.pem
echo "gen-certs.sh: wrote $PWD/{ca.pem,ca.key,router.pem,router.key,credentials.txt,secure.env}"
echo "gen-certs.sh: router certificate names: $san"
