#!/usr/bin/env bash
# The cluster test: the learner and two actors as containers on a compose
# network, built from deploy/Dockerfile and run by deploy/docker-compose.yml.
# It checks that the policy version advances and both actors contribute,
# stops one actor, restarts the learner, and checks that training resumes
# from the checkpoint on the volume with the remaining actor reconnected.
#
# No image registry is reachable here, so the base image is made locally:
# a root filesystem holding only the dynamic loader and the libraries the
# binaries (and /bin/sh) link, imported with `docker import`; the image is
# the Dockerfile's `runtime-local` target (host-built binaries) on that
# base. Users build the conventional full image instead.
#
#   deploy/test-cluster.sh            (uses target/debug binaries; CMAPPO_BIN_DIR to change)
#
# Skips, saying so, when no Docker engine answers.
set -euo pipefail
cd "$(dirname "$0")/.."

say() { printf '[cluster-test] %s\n' "$*"; }

if ! docker info >/dev/null 2>&1; then
  say "SKIP: no Docker engine answers ('docker info' failed); the cluster test did not run"
  exit 0
fi
if docker compose version >/dev/null 2>&1; then
  COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null 2>&1; then
  COMPOSE=(docker-compose)
else
  say "SKIP: neither 'docker compose' nor 'docker-compose' is installed"
  exit 0
fi

BIN_DIR=${CMAPPO_BIN_DIR:-target/debug}
if [[ ! -x $BIN_DIR/learner || ! -x $BIN_DIR/actor ]]; then
  say "building the binaries"
  cargo build --locked --bin learner --bin actor
fi

start=$(date +%s)
tag=$$
PROJECT=cmappo-cluster-$tag
BASE=cmappo-base:cluster-$tag
IMAGE=cmappo:cluster-$tag
work=$(mktemp -d)
DC=("${COMPOSE[@]}" -f deploy/docker-compose.yml -p "$PROJECT")

cleanup() {
  local rc=$?
  if [[ $rc -ne 0 ]]; then
    say "FAILED; learner log tail:"
    "${DC[@]}" logs --no-color --tail 40 learner 2>/dev/null || true
    "${DC[@]}" logs --no-color --tail 10 actor 2>/dev/null || true
  fi
  "${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
  docker rmi -f "$IMAGE" "$BASE" >/dev/null 2>&1 || true
  rm -f deploy/bin/learner deploy/bin/actor
  rm -rf "$work"
  exit $rc
}
trap cleanup EXIT

# 1. A base image from this machine's loader and libraries.
say "making the base image $BASE"
root=$work/rootfs
mkdir -p "$root"/{bin,etc,tmp,data}
chmod 1777 "$root/tmp"
# /bin/sh, mkdir and chown for the Dockerfile's RUN line.
tools=(/bin/sh "$(command -v mkdir)" "$(command -v chown)")
for f in "$BIN_DIR/learner" "$BIN_DIR/actor" "${tools[@]}"; do
  ldd "$f" | grep -o '/[^ )]*' || true
done | sort -u | while read -r lib; do
  cp --parents -L "$lib" "$root"
done
for t in "${tools[@]}"; do
  cp -L "$t" "$root/bin/"
done
echo 'root:x:0:0:root:/root:/bin/sh' >"$root/etc/passwd"
echo 'root:x:0:' >"$root/etc/group"
tar -C "$root" -c . | docker import - "$BASE" >/dev/null

# 2. The image: deploy/Dockerfile, target runtime-local.
say "building $IMAGE (deploy/Dockerfile --target runtime-local)"
cp "$BIN_DIR/learner" "$BIN_DIR/actor" deploy/bin/
docker build -q -f deploy/Dockerfile --target runtime-local \
  --build-arg BASE_IMAGE="$BASE" -t "$IMAGE" . >/dev/null

# 3. The cluster: a learner and two actors.
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
echo "CMAPPO_TOKEN=cluster-$tag-$RANDOM$RANDOM" >"$work/cmappo.env"
export CMAPPO_IMAGE=$IMAGE CMAPPO_PRESET=smoke CMAPPO_ENV_FILE=$work/cmappo.env \
  CMAPPO_METRICS_PORT=$port CMAPPO_ENVS=4
say "starting the learner and 2 actors (metrics on 127.0.0.1:$port)"
"${DC[@]}" up -d --no-build --scale actor=2 >/dev/null 2>&1

metrics() { curl -sf "http://127.0.0.1:$port/metrics" || true; }
value() { metrics | awk -v k="$1" '$1 == k { print $2 }' | tail -1; }
active_actors() { metrics | awk '/^cmappo_actor_samples_total/ && $2 > 0 { n++ } END { print n + 0 }'; }
wait_until() { # what, seconds, condition...
  local what=$1 secs=$2
  shift 2
  local t0
  t0=$(date +%s)
  until "$@"; do
    if (($(date +%s) - t0 > secs)); then
      say "timed out after ${secs}s waiting for $what"
      return 1
    fi
    sleep 1
  done
}
version_at_least() { local v; v=$(value cmappo_policy_version); [[ -n $v ]] && (($(printf '%.0f' "$v") >= $1)); }
actors_at_least() { (($(active_actors) >= $1)); }

wait_until "policy version 3" 180 version_at_least 3
wait_until "both actors contributing" 120 actors_at_least 2
v1=$(printf '%.0f' "$(value cmappo_policy_version)")
say "saw: version $v1, $(active_actors) actors contributing"
health=$("${DC[@]}" exec -T learner learner health 2>/dev/null | tr -d '\r')
say "saw: learner health: $health"
[[ $health == SERVING ]]
learner_id=$("${DC[@]}" ps -q learner)
healthy() { [[ $(docker inspect -f '{{.State.Health.Status}}' "$learner_id") == healthy ]]; }
wait_until "Docker's HEALTHCHECK to report the learner healthy" 90 healthy
say "saw: docker reports the learner container healthy"

# 4. Stop one actor: training goes on with the other.
victim=$("${DC[@]}" ps -q actor | tail -1)
docker stop "$victim" >/dev/null
wait_until "version $((v1 + 3)) with one actor" 180 version_at_least $((v1 + 3))
v2=$(printf '%.0f' "$(value cmappo_policy_version)")
say "saw: one actor stopped, version $v2"

# 5. Restart the learner: it checkpoints on SIGTERM, resumes from the volume,
#    and the remaining actor reconnects by itself.
"${DC[@]}" restart learner >/dev/null 2>&1
wait_until "the restarted learner" 120 version_at_least 0
resumed=$("${DC[@]}" logs --no-color learner | grep -a 'resumed' | tail -1 | grep -o 'version=[0-9]*' | cut -d= -f2)
say "saw: learner restarted, resumed at version ${resumed:-?}"
[[ -n $resumed ]] && ((resumed >= v2))
wait_until "new versions after the restart" 180 version_at_least $((resumed + 2))
wait_until "the remaining actor reconnected" 120 actors_at_least 1
v3=$(printf '%.0f' "$(value cmappo_policy_version)")
say "saw: version $v3 after the restart, $(active_actors) actor(s) contributing"

say "PASS in $(($(date +%s) - start)) s: versions $v1 -> $v2 -> restart at $resumed -> $v3"
