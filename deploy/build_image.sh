#!/usr/bin/env bash
# Build the compose stack's images with podman on a machine with no image registry.
#
#   deploy/build_image.sh            build what is missing or out of date (podman's layer cache)
#   deploy/build_image.sh --remove   remove the three images again
#   deploy/build_image.sh --print-mirror   the Debian mirror it would debootstrap from (DEBIAN_MIRROR, else
#                                    the bookworm URI of this machine's apt sources, APT_DIR=/etc/apt)
#
# 1. localhost/rpf-base:bookworm  a Debian bookworm root file system made by debootstrap
#    (python3, python3-venv, ca-certificates; Debian's mirror is reachable where no image
#    registry is), imported with `podman import`.  Made once; FORCE_BASE=1 remakes it.
# 2. localhost/rpf-highway:latest deploy/Dockerfile with BASE=the image above.  If WHEELS
#    (default /opt/wheels) holds torch-2.13.0+cpu, it is mounted into the build and used instead
#    of download.pytorch.org.  The build uses the host's network (pip needs PyPI) and its CA
#    bundle (CA_BUNDLE, default /etc/ssl/certs/ca-certificates.crt).
# 3. localhost/rpf-prometheus:latest  deploy/Dockerfile.prometheus on the same base.
# podman runs with deploy/containers.conf (runc, lowered ulimits: docs/deployment.md) unless
# CONTAINERS_CONF already names one.  Needs root, podman, runc and debootstrap.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
export CONTAINERS_CONF=${CONTAINERS_CONF:-$here/containers.conf}
base=${RPF_BASE_IMAGE:-localhost/rpf-base:bookworm}
image=${RPF_IMAGE:-localhost/rpf-highway:latest}
prom=${RPF_PROMETHEUS_IMAGE:-localhost/rpf-prometheus:latest}
log() { echo "build_image: $*" >&2; }
need() { command -v "$1" >/dev/null 2>&1 || { log "needs $1 (apt-get install $2)"; exit 1; }; }
# The Debian mirror: DEBIAN_MIRROR, else the one this machine's own apt uses for bookworm (its
# sources), so no mirror host is written into the repository.
apt_mirror() {
  local f apt=${APT_DIR:-/etc/apt}
  for f in "$apt"/sources.list.d/*.sources; do       # deb822: URIs: ... / Suites: bookworm ...
    [ -r "$f" ] || continue
    awk 'BEGIN{RS=""} /(^|\n)Types:[^\n]*deb/ && /(^|\n)Suites:[^\n]*bookworm([ \n]|$)/ && !/debian-security/ {
           if (match($0, /URIs:[ \t]*[^ \t\n]+/)) { u = substr($0, RSTART, RLENGTH); sub(/URIs:[ \t]*/, "", u);
             print u; exit } }' "$f"
  done | head -n 1
  for f in "$apt"/sources.list "$apt"/sources.list.d/*.list; do   # one-line: deb URI bookworm main
    [ -r "$f" ] || continue
    awk '$1 == "deb" { for (i = 2; i < NF; i++) if ($i ~ /^[a-z]+:\/\// && $(i + 1) == "bookworm") { print $i; exit } }' \
      "$f"
  done | head -n 1
}
mirror=${DEBIAN_MIRROR:-$(apt_mirror | head -n 1)}
if [ "${1:-}" = "--print-mirror" ]; then                # what the debootstrap below would use
  echo "$mirror"; [ -n "$mirror" ]; exit
fi
wheels=${WHEELS:-/opt/wheels}

need podman podman
need runc runc

if [ "${1:-}" = "--remove" ]; then
  for i in "$image" "$prom" "$base"; do
    podman image exists "$i" && podman rmi "$i" >/dev/null && log "removed $i"
  done
  podman image prune -f --filter label=rpf.project=rpf-highway >/dev/null
  exit 0
elif [ $# -gt 0 ]; then
  log "unknown argument $1 (expected nothing or --remove)"; exit 2
fi

if [ "${FORCE_BASE:-0}" = 1 ] || ! podman image exists "$base"; then
  need debootstrap debootstrap
  [ "$(id -u)" = 0 ] || { log "debootstrap needs root"; exit 1; }
  [ -n "$mirror" ] || { log "no bookworm mirror in this machine's apt sources: set DEBIAN_MIRROR"; exit 1; }
  tmp=$(mktemp -d /var/tmp/rpf-rootfs.XXXXXX)
  trap 'rm -rf "$tmp"' EXIT
  log "debootstrap bookworm from $mirror (about a minute)"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    bookworm "$tmp/root" "$mirror" >"$tmp/debootstrap.log" 2>&1 \
    || { tail -20 "$tmp/debootstrap.log" >&2; log "debootstrap failed"; exit 1; }
  # As in Debian's official images: packages installed later never start services.
  printf '#!/bin/sh\nexit 101\n' >"$tmp/root/usr/sbin/policy-rc.d"
  chmod 755 "$tmp/root/usr/sbin/policy-rc.d"
  rm -rf "$tmp/root/var/cache/apt/archives/"*.deb "$tmp/root/var/lib/apt/lists/"*
  tar -C "$tmp/root" --numeric-owner -c . \
    | podman import --change 'CMD ["/bin/bash"]' - "$base" >/dev/null
  rm -rf "$tmp"
  trap - EXIT
  log "imported $base"
fi

torch_args=()
if compgen -G "$wheels/torch-2.13.0+cpu-*.whl" >/dev/null; then
  torch_args=(--volume "$wheels:/wheels:ro" --build-arg WHEELS=/wheels --build-arg TORCH_INDEX=)
  log "torch from $wheels"
fi
# Where HTTPS goes through an intercepting proxy (this machine), pip in the build must trust
# the host's CA bundle: it is mounted read-only and named by PIP_CERT.
ca=${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
ca_args=()
[ -f "$ca" ] && ca_args=(--volume "$ca:/etc/rpf-build-ca.crt:ro" --build-arg PIP_CERT=/etc/rpf-build-ca.crt)
log "building $image"
podman build -q --network host --build-arg BASE="$base" "${torch_args[@]}" "${ca_args[@]}" \
  -t "$image" -f "$here/Dockerfile" "$repo" >/dev/null
log "building $prom"
podman build -q --network host --build-arg BASE="$base" \
  -t "$prom" -f "$here/Dockerfile.prometheus" "$here" >/dev/null
# Layers of earlier builds that no tag names any more.
podman image prune -f --filter label=rpf.project=rpf-highway >/dev/null
log "ready: $image, $prom"
