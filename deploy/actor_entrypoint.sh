#!/bin/sh
# rpf-actor in one container of a scaled compose service (`up --scale actor=N`).  The
# replicas share one command line, so each takes its actor id from its own host name (the
# container id: stable across restarts of that container) unless RPF_ACTOR_ID is set.  The id
# seeds the actor's random stream and names its status key and its rows in episodes.csv;
# replay tells writers apart by a random writer id of their own, so even a rare clash of two
# hashed ids loses no transitions.
set -eu
host=$(cat /proc/sys/kernel/hostname)
id=${RPF_ACTOR_ID:-$(( $(printf %s "$host" | cksum | cut -d' ' -f1) % 1000000 ))}
exec rpf-actor --actor-id "$id" "$@"
