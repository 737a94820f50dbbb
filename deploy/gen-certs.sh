#!/usr/bin/env bash
# Make what the secured router (router-secure.json5) needs, with openssl:
#   ca.pem, ca.key        a certificate authority of your own (keep ca.key private)
#   router.pem, router.key the router's TLS certificate (names: router, localhost, 127.0.0.1,
#                          and every NAME given) and its private key
#   credentials.txt       user:password of each role, for the router (keep private); `host` is
#                          the user of the routers of other hosts that join this one
#   secure.env            the same passwords as BHER_PASSWORD_<ROLE>=..., for docker compose
#
# usage: deploy/gen-certs.sh [OUT_DIR] [NAME ...]
#   OUT_DIR defaults to deploy/certs (git-ignored). A NAME is another host name or IP address
#   by which clients reach the router, e.g. the first machine of a two-machine cluster.
# It refuses to overwrite an existing CA: delete OUT_DIR to start again.
#
# usage: deploy/gen-certs.sh --host HOST [OUT_DIR] [NAME ...]
#   With the CA already in OUT_DIR: the bundle of a host whose own router (router-host-secure.json5)
#   joins this one, in OUT_DIR/hosts/HOST/, to be copied to that host as its deploy/certs/:
#     ca.pem                 the CA (to trust the first router, and to be trusted by its actors)
#     router.pem, router.key the host router's certificate (CN HOST; names router, localhost,
#                            127.0.0.1, HOST and every NAME) and its private key
#     credentials.txt        actor:password, the host router's dictionary for its own actors
#     secure.env             BHER_PASSWORD_ACTOR (its actors' own password),
#                            BHER_PASSWORD_HOST (the `host` user's password at the first router)
#                            and placeholders for the roles that run on the first machine only
#   It signs with ca.key but never copies it; it refuses to overwrite an existing bundle.
set -euo pipefail
host=""
if [[ ${1:-} == --host ]]; then
  host=${2:?usage: gen-certs.sh --host HOST [OUT_DIR] [NAME ...]}
  if [[ ! $host =~ ^[A-Za-z0-9][A-Za-z0-9.-]*$ ]]; then
    echo "gen-certs.sh: --host $host: a host name or address, please" >&2
    exit 1
  fi
  shift 2
fi
out=${1:-$(dirname "$0")/certs}
shift || true
days=${BHER_CERT_DAYS:-825}
roles=(learner replay actor evaluator monitor host)

san="DNS:router,DNS:localhost,IP:127.0.0.1"
for name in ${host:+"$host"} "$@"; do
  if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san+=",IP:$name"; else san+=",DNS:$name"; fi
done

# sign_router CN: router.key and router.pem in the current folder, for the names in $san
sign_router() {
  openssl req -newkey rsa:3072 -sha256 -nodes -keyout router.key -out router.csr \
    -subj "/CN=$1" 2>/dev/null
  cat > router.ext <<EXT
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth
subjectAltName=$san
EXT
  openssl x509 -req -sha256 -days "$days" -in router.csr -CA "$2/ca.pem" -CAkey "$2/ca.key" \
    -CAcreateserial -CAserial "$2/ca.srl" -out router.pem -extfile router.ext 2>/dev/null
  rm -f router.csr router.ext "$2/ca.srl"
}

if [[ -n $host ]]; then
  ca=$(cd "$out" && pwd)
  for f in ca.pem ca.key secure.env; do
    if [[ ! -e $ca/$f ]]; then
      echo "gen-certs.sh: $ca/$f is missing: run gen-certs.sh $out first" >&2
      exit 1
    fi
  done
  host_pw=$(sed -n 's/^BHER_PASSWORD_HOST=//p' "$ca/secure.env")
  if [[ -z $host_pw ]]; then
    echo "gen-certs.sh: $ca/secure.env has no BHER_PASSWORD_HOST (made by an older" \
         "gen-certs.sh): add a host:PASSWORD line to credentials.txt and" \
         "BHER_PASSWORD_HOST=PASSWORD to secure.env" >&2
    exit 1
  fi
  if [[ -e $ca/hosts/$host ]]; then
    echo "gen-certs.sh: $ca/hosts/$host exists; remove it to make a new bundle" >&2
    exit 1
  fi
  umask 077
  mkdir -p "$ca/hosts/$host"
  cd "$ca/hosts/$host"
  cp "$ca/ca.pem" ca.pem
  sign_router "$host" "$ca"
  pw=$(openssl rand -hex 16)
  echo "actor:$pw" > credentials.txt
  {
    echo "BHER_PASSWORD_ACTOR=$pw"
    echo "BHER_PASSWORD_HOST=$host_pw"
    echo "# the first machine's roles do not run here; docker compose wants a value for each"
    for role in learner replay evaluator monitor; do
      echo "BHER_PASSWORD_${role^^}=not-on-this-host"
    done
  } > secure.env
  chmod 644 ca.pem router.pem
  echo "gen-certs.sh: wrote $PWD/{ca.pem,router.pem,router.key,credentials.txt,secure.env}"
  echo "gen-certs.sh: $host's router certificate names: $san"
  exit 0
fi

mkdir -p "$out"
cd "$out"
if [[ -e ca.pem ]]; then
  echo "gen-certs.sh: $PWD/ca.pem exists; remove $PWD to make new certificates" >&2
  exit 1
fi
umask 077

openssl req -x509 -newkey rsa:3072 -sha256 -nodes -days "$days" \
  -keyout ca.key -out ca.pem -subj "/CN=bher-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  2>/dev/null
sign_router router "$PWD"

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
