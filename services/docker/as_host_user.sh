#!/bin/sh
# Entry point of the compose `eval` service: runs its command as HOMER_UID:HOMER_GID (the host
# user; default 1000:1000), so that what it writes to the ./out bind mount belongs to them.
# It starts as root for one thing only: an output folder the engine has just made for the mount
# (empty and owned by root) is handed to that user first. HOMER_UID=0 (e.g. rootless Docker,
# where the container's root is the host user) runs the command as root.
set -eu
uid=${HOMER_UID:-1000}
gid=${HOMER_GID:-1000}
out=${HOMER_OUT_DIR:-/out}

as_user=
if [ "$(id -u)" = 0 ] && [ "$uid" != 0 ]; then
  if [ -d "$out" ] && [ "$(stat -c %u "$out")" = 0 ] && [ -z "$(ls -A "$out")" ]; then
    chown "$uid:$gid" "$out"
  fi
  as_user="setpriv --reuid=$uid --regid=$gid --clear-groups --"
fi
if [ -d "$out" ] && ! $as_user test -w "$out"; then
  echo "$out (./out on the host, or HOMER_OUT) is not writable by uid $uid gid $gid:" \
       "make it theirs, or set HOMER_UID/HOMER_GID to its owner (id -u, id -g)" >&2
  exit 1
fi
# shellcheck disable=SC2086
exec $as_user "$@"
