#!/usr/bin/env bash
# The CPU stack of docker-compose.yml end to end, on a real Docker engine:
# build the CPU image, bring wbc, keypoints and policy up, wait until all three are healthy, run
# the `eval` profile (HOMER_EPISODES episodes, default 2) into a temporary output folder, check
# that results.json holds that many episodes and belongs to the eval user, and tear the stack
# down again (always). Run from anywhere:  make compose-check  (or services/docker/compose_check.sh)
#
# Environment:
#   HOMER_COMPOSE           compose command (default: `docker compose` if it works, else `docker-compose`)
#   HOMER_COMPOSE_HOSTNET   1: run a host-networking copy of the compose file, for an engine without a
#                           bridge network (published ports dropped, service names on 127.0.0.1, the
#                           servers bound to 127.0.0.1, builds on the host network); 0: never;
#                           unset: when the engine has no `bridge` network
#   HOMER_TORCH_WHEELS      folder holding the torch CPU wheel (torch-2.13.0+cpu-*.whl), served to the
#                           build on 127.0.0.1 as its torch index (host networking only; by default
#                           pip's find-links folders, if one holds the wheel; else the PyTorch index)
#   HOMER_TORCH_INDEX_PORT  the port it is served on (default 50059)
#   HOMER_EPISODES          episodes of the eval run (default 2)
#   HOMER_CHECK_PROJECT     compose project name (default homercheck)
#   HOMER_CHECK_WAIT_S      how long to wait for the servers to become healthy (default 300)
#   HOMER_CHECK_EVAL_S      how long the eval run may take (default 1200)
# In host-networking mode the servers take ports 50051-50053 of the host's loopback; with a bridge
# they are published there. Either way those ports must be free.
set -euo pipefail
cd "$(dirname "$0")/../.."

TORCH_WHEEL_GLOB="torch-2.13.0+cpu-cp311-*.whl"
PROJECT=${HOMER_CHECK_PROJECT:-homercheck}
EPISODES=${HOMER_EPISODES:-2}
WAIT_S=${HOMER_CHECK_WAIT_S:-300}
EVAL_S=${HOMER_CHECK_EVAL_S:-1200}
SERVERS=(wbc keypoints policy)

log() { printf '[compose-check %(%H:%M:%S)T] %s\n' -1 "$*"; }
die() { log "FAIL: $*"; exit 1; }

if [ -n "${HOMER_COMPOSE:-}" ]; then
  read -r -a COMPOSE_CMD <<<"$HOMER_COMPOSE"
elif docker compose version >/dev/null 2>&1; then
  COMPOSE_CMD=(docker compose)
elif command -v docker-compose >/dev/null; then
  COMPOSE_CMD=(docker-compose)
else
  die "neither 'docker compose' nor 'docker-compose' found"
fi
docker info >/dev/null 2>&1 || die "no Docker engine answers (docker info)"

# A Python with PyYAML for the host-networking copy: the project's venv, else python3.
PY=python3
[ -x .venv/bin/python ] && PY=.venv/bin/python

WORK=$(mktemp -d /tmp/homer-compose-check.XXXXXX)
COMPOSE_FILE=docker-compose.yml
WHEEL_SERVER_PID=
STATUS=1

compose() { "${COMPOSE_CMD[@]}" -p "$PROJECT" -f "$COMPOSE_FILE" --project-directory . "$@"; }

cleanup() {
  local rc=$?
  set +e
  if [ "$STATUS" -ne 0 ]; then
    log "logs of the failed run:"
    compose --profile eval logs --no-color --tail 40 2>&1 | tail -n 160
  fi
  log "tearing down"
  compose --profile eval down --remove-orphans --timeout 10 >/dev/null 2>&1 \
    || compose --profile eval down --remove-orphans >/dev/null 2>&1
  [ -n "$WHEEL_SERVER_PID" ] && kill "$WHEEL_SERVER_PID" 2>/dev/null
  rm -rf "$WORK"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# -- networking ---------------------------------------------------------------------------------
HOSTNET=${HOMER_COMPOSE_HOSTNET:-}
if [ -z "$HOSTNET" ]; then
  if docker network inspect bridge >/dev/null 2>&1; then HOSTNET=0; else HOSTNET=1; fi
fi
if [ "$HOSTNET" = 1 ]; then
  COMPOSE_FILE=$WORK/docker-compose.hostnet.yml
  "$PY" - docker-compose.yml "$COMPOSE_FILE" <<'PY'
import json, sys, yaml
src, out = sys.argv[1], sys.argv[2]
doc = json.loads(json.dumps(yaml.safe_load(open(src))))   # merge keys resolved, no shared nodes
names = list(doc["services"])
for svc in doc["services"].values():
    svc.pop("ports", None)               # host networking publishes nothing
    svc["network_mode"] = "host"
    svc["extra_hosts"] = [f"{name}:127.0.0.1" for name in names]
    if isinstance(svc.get("build"), dict):
        svc["build"]["network"] = "host"
    # the servers' ports are the host's own now: keep them on its loopback
    svc["command"] = ["127.0.0.1" if part == "0.0.0.0" else part for part in svc["command"]]
open(out, "w").write(f"# {src} with host networking (service names on 127.0.0.1)\n" + yaml.safe_dump(doc, sort_keys=False))
PY
  log "host networking: ${COMPOSE_FILE} (the servers on 127.0.0.1:50051-50053)"

  if [ -z "${HOMER_TORCH_INDEX_URL:-}" ]; then
    wheel_dirs=${HOMER_TORCH_WHEELS:-"${PIP_FIND_LINKS:-} $(pip config get global.find-links 2>/dev/null || true)"}
    wheel=
    for dir in $wheel_dirs; do
      dir=${dir#file://}
      # shellcheck disable=SC2086
      for candidate in "$dir"/$TORCH_WHEEL_GLOB; do [ -f "$candidate" ] && wheel=$candidate && break 2; done
    done
    if [ -n "$wheel" ]; then
      mkdir -p "$WORK/torch-index/torch"
      ln -s "$(readlink -f "$wheel")" "$WORK/torch-index/torch/$(basename "$wheel")"
      port=${HOMER_TORCH_INDEX_PORT:-50059}   # fixed: the URL is a build argument, part of the layer cache key
      "$PY" -m http.server --bind 127.0.0.1 --directory "$WORK/torch-index" "$port" >"$WORK/torch-index.log" 2>&1 &
      WHEEL_SERVER_PID=$!
      for _ in $(seq 20); do
        "$PY" -c "import urllib.request as u; u.urlopen('http://127.0.0.1:$port/torch/', timeout=1)" 2>/dev/null && break
        kill -0 "$WHEEL_SERVER_PID" 2>/dev/null || die "cannot serve the torch wheel on 127.0.0.1:$port: $(tail -n 1 "$WORK/torch-index.log")"
        sleep 0.5
      done
      export HOMER_TORCH_INDEX_URL="http://127.0.0.1:$port/"
      log "torch index for the build: $HOMER_TORCH_INDEX_URL ($(basename "$wheel"))"
    fi
  fi
elif [ -n "${HOMER_TORCH_WHEELS:-}" ]; then
  die "HOMER_TORCH_WHEELS needs host networking (HOMER_COMPOSE_HOSTNET=1)"
fi

# -- output folder, owned by the user the eval runs as ------------------------------------------
OUT=$WORK/out
mkdir -p "$OUT"
HOMER_UID=${HOMER_UID:-$(id -u)}
HOMER_GID=${HOMER_GID:-$(id -g)}
# Run as root, the check still runs the eval as a non-root user (its entry point hands it $OUT).
if [ "$HOMER_UID" = 0 ]; then HOMER_UID=1000 HOMER_GID=1000; fi
chmod 755 "$WORK"
export HOMER_OUT=$OUT HOMER_UID HOMER_GID HOMER_EPISODES=$EPISODES
unset HOMER_KEYPOSE_RUN HOMER_DENSE_RUN   # the shipped policy
mkdir -p runs                             # mounted by the policy server (else the engine makes it, as root)
log "compose: ${COMPOSE_CMD[*]} ($("${COMPOSE_CMD[@]}" version --short 2>/dev/null || true)), project $PROJECT, eval as $HOMER_UID:$HOMER_GID into $OUT"

# -- build -------------------------------------------------------------------------------------
compose config --quiet || die "compose config"
log "building the CPU image (homer-cpu:latest)"
start=$SECONDS
compose build wbc || die "the CPU image did not build"
log "built in $((SECONDS - start)) s: $(docker image inspect -f '{{.Size}}' homer-cpu:latest | awk '{printf "%.2f GB", $1 / 1e9}')"

# -- servers -----------------------------------------------------------------------------------
log "starting ${SERVERS[*]}"
compose up -d "${SERVERS[@]}" || die "compose up"
start=$SECONDS
while :; do
  pending=()
  for service in "${SERVERS[@]}"; do
    id=$(compose ps -q "$service")
    [ -n "$id" ] || die "$service has no container"
    state=$(docker inspect -f '{{.State.Status}} {{if .State.Health}}{{.State.Health.Status}}{{end}}' "$id")
    case "$state" in
      "running healthy") ;;
      exited*|dead*) die "$service $state (exit code $(docker inspect -f '{{.State.ExitCode}}' "$id"))" ;;
      *) pending+=("$service:${state// /,}") ;;
    esac
  done
  [ ${#pending[@]} -eq 0 ] && break
  [ $((SECONDS - start)) -ge "$WAIT_S" ] && die "not healthy after ${WAIT_S} s: ${pending[*]}"
  sleep 3
done
log "healthy after $((SECONDS - start)) s: ${SERVERS[*]}"
for service in "${SERVERS[@]}"; do
  compose exec -T "$service" python -m homer.services.healthcheck "127.0.0.1:$(case $service in wbc) echo 50051;; keypoints) echo 50052;; policy) echo 50053;; esac)" \
    | sed "s/^/  $service: /"
done

# -- evaluation --------------------------------------------------------------------------------
log "eval profile: $EPISODES episode(s)"
start=$SECONDS
timeout "$EVAL_S" "${COMPOSE_CMD[@]}" -p "$PROJECT" -f "$COMPOSE_FILE" --project-directory . --profile eval \
  run --rm eval || die "the eval run failed (exit $?)"
log "eval finished in $((SECONDS - start)) s"

RESULTS=$OUT/results.json
[ -f "$RESULTS" ] || die "no $RESULTS"
owner=$(stat -c %u:%g "$RESULTS")
[ "$owner" = "$HOMER_UID:$HOMER_GID" ] || die "$RESULTS is owned by $owner, not $HOMER_UID:$HOMER_GID"
"$PY" - "$RESULTS" "$EPISODES" <<'PY' || die "results.json is not what the eval should write"
import json, sys
summaries = json.load(open(sys.argv[1]))
episodes = int(sys.argv[2])
assert isinstance(summaries, list) and len(summaries) == 1, summaries
s = summaries[0]
assert s["episodes"] == episodes == len(s["results"]), (s["episodes"], len(s["results"]))
errors = [r["error"] for r in s["results"] if r.get("error")]
assert not errors, errors
print(f"  results.json: {s['task']} {s['label']}: {s['successes']}/{s['episodes']} successes, "
      f"mean {s['mean_steps']:.1f} steps, {s['mean_step_ms']:.0f} ms per step")
PY
log "images:"
docker images --format '{{.Repository}}:{{.Tag}}  {{.Size}}' | grep '^homer-' | sed 's/^/  /'
STATUS=0
log "PASS"
