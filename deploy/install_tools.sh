#!/usr/bin/env bash
# What `make deploy-test` needs from Debian, installed when missing: podman with runc (crun
# fails in this sandbox), Debian's docker-compose 1.29 (it drives the stack through podman's
# Docker-compatible API: deploy/podman_stack.py), debootstrap (the base image's root file
# system: no image registry is reachable here).  Each command is named like its package.
set -euo pipefail
need=()
for tool in podman runc docker-compose debootstrap; do
  command -v "$tool" >/dev/null 2>&1 || need+=("$tool")
done
[ "${#need[@]}" -eq 0 ] && exit 0
[ "$(id -u)" = 0 ] || { echo "install_tools: needs root to install ${need[*]}" >&2; exit 1; }
echo "install_tools: installing ${need[*]} (apt)" >&2
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
