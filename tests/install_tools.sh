#!/usr/bin/env bash
# The Debian tools the tests use as real parts, installed when missing: Prometheus (server and
# promtool: tests/test_metrics*.py, test_compose.py), docker-compose (validates
# deploy/docker-compose.yml), iproute2 (`ip netns`: tests/test_netns.py) and openssl (the TLS
# tests' certificates).  `make test` runs this first; `.ci/run` calls `make test`.
#
# Needs root and apt-get.  Without them it installs nothing, says what is missing and exits 0:
# the tests that need a missing tool skip, and the run ends by naming each (tests/conftest.py).
set -euo pipefail
need=()
command -v promtool >/dev/null 2>&1 && command -v prometheus >/dev/null 2>&1 || need+=(prometheus)
command -v docker-compose >/dev/null 2>&1 || need+=(docker-compose)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
command -v openssl >/dev/null 2>&1 || need+=(openssl)
[ "${#need[@]}" -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "install_tools: missing ${need[*]}; not root with apt-get, so not installing them:" \
       "the tests that need them will skip (as root: tests/install_tools.sh)" >&2
  exit 0
fi
echo "install_tools: installing ${need[*]} (apt)" >&2
# Install, do not start: Debian's prometheus starts a daemon on :9090 from its postinst (init
# script or systemd unit) unless /usr/sbin/policy-rc.d says 101 ("not allowed").  Container
# images ship one; where there is none, one is put there for the install and removed after.
policy=/usr/sbin/policy-rc.d
if [ ! -e "$policy" ]; then
  printf '#!/bin/sh\nexit 101\n' > "$policy" && chmod 755 "$policy"
  trap 'rm -f "$policy"' EXIT
fi
if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
       apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null; }; then
  echo "install_tools: apt-get could not install ${need[*]}: the tests that need them will skip" >&2
fi
exit 0
