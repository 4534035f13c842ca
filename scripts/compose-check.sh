#!/usr/bin/env bash
# Runs compose.yaml for real on this host, end to end, and checks it:
#   docker (and compose) installed and running; the dcrl image built (on a local Debian base and a local CPU torch
#   wheel where the public ones cannot be reached); the secured router (`dcrl secure init` as compose.yaml's header
#   says; compose.local.yaml's `dcrl router` where the eclipse/zenoh image cannot be pulled); a training run across
#   the containers to a test success target; `--scale actor=N` adding actors the learner takes episodes from; a
#   killed learner brought back by `restart: on-failure` and continuing from its checkpoint; the run folder copied
#   out; then everything it started removed (containers, network, volume, secrets), also on failure. The images stay
#   cached, so a rerun is quick. Prints a summary with the times.
#
#   bash scripts/compose-check.sh                 # FetchReach-v4 to 0.9, 4 actors
#   DCRL_CHECK_ENV=FetchPush-v4 DCRL_CHECK_PRESET=fast DCRL_CHECK_TIMEOUT=7200 bash scripts/compose-check.sh
#
# Settings (environment): DCRL_CHECK_ENV (FetchReach-v4), DCRL_CHECK_PRESET (single-worker), DCRL_CHECK_TARGET
# (0.9), DCRL_CHECK_ACTORS (4), DCRL_CHECK_TIMEOUT (seconds to reach the target, 900), DCRL_CHECK_OUT (where the
# run folder lands, runs/compose-check), DCRL_CHECK_PROJECT (the compose project, dcrl-check), DCRL_CHECK_MIRROR
# (the Debian mirror for a local base; default the one apt uses), DCRL_CHECK_WHEELS (a folder with a CPU torch
# wheel; default pip's find-links), DCRL_CHECK_CA (a CA bundle for pip in the build; default pip's cert or the
# system bundle), DCRL_CHECK_PIP_INDEX_URL (pip's index in the build; default PyPI).
# Needs root (or sudo) where it installs docker or starts dockerd, and to kill the learner's process.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD

ENV_ID=${DCRL_CHECK_ENV:-FetchReach-v4}
PRESET=${DCRL_CHECK_PRESET:-single-worker}
TARGET=${DCRL_CHECK_TARGET:-0.9}
ACTORS=${DCRL_CHECK_ACTORS:-4}
TIMEOUT=${DCRL_CHECK_TIMEOUT:-900}
OUT=${DCRL_CHECK_OUT:-$REPO/runs/compose-check}
PROJECT=${DCRL_CHECK_PROJECT:-dcrl-check}
IMAGE=$(sed -n 's/^ *image: *\(dcrl:[^ ]*\) *$/\1/p' compose.yaml | head -1)
ROUTER_IMAGE=$(sed -n 's/^ *image: *\(eclipse\/zenoh:[^ ]*\) *$/\1/p' compose.yaml | head -1)
PYTHON_BASE=$(sed -n 's/^ARG BASE_IMAGE=//p' Dockerfile)
TORCH_PIN=$(grep -o '"torch==[^"]*"' Dockerfile | head -1 | tr -d '"' | sed 's/torch==//')
LOCAL_BASE=dcrl-base:bookworm
LOCAL_WHEELS=dcrl-wheels:local
SUDO=""
[ "$(id -u)" = 0 ] || SUDO=sudo

T0=$(date +%s.%N)
SUMMARY=()
elapsed() { awk -v a="$1" -v b="${2:-$(date +%s.%N)}" 'BEGIN { printf "%.1f", b - a }'; }
say() { printf '[%6ss] %s\n' "$(elapsed "$T0")" "$*"; }
note() { SUMMARY+=("$(printf '%-44s %s' "$1" "$2")"); say "$1: $2"; }
die() { say "FAILED: $*"; exit 1; }

WORK=""
MONITOR=$PROJECT-monitor
DOCKERD_STARTED=""
cleanup() {
  status=$?
  trap - EXIT INT TERM
  if [ -n "$WORK" ]; then
    cd "$WORK" 2>/dev/null || true
    say "tearing down"
    if [ $status -ne 0 ]; then compose logs --tail=20 2>&1 | tail -80 || true; fi
    docker rm -f "$MONITOR" >/dev/null 2>&1 || true
    t=$(date +%s.%N)
    compose down -v --remove-orphans --timeout 10 >/dev/null 2>&1 || true
    note "teardown (down -v)" "$(elapsed "$t") s"
    left=$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT" | wc -l)
    [ "$left" = 0 ] || say "left behind: $left containers of $PROJECT"
    cd / && $SUDO rm -rf "$WORK"
  fi
  [ -z "$DOCKERD_STARTED" ] || say "dockerd (pid $DOCKERD_STARTED), started by this check, keeps running: the images stay cached"
  echo
  echo "== compose check: $([ $status -eq 0 ] && echo PASSED || echo FAILED) =="
  printf '  %s\n' "${SUMMARY[@]}"
  printf '  %-44s %s\n' "total" "$(elapsed "$T0") s"
  exit $status
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# --- docker and compose -----------------------------------------------------------------------------------------
say "docker"
if ! docker info >/dev/null 2>&1 && ! command -v dockerd >/dev/null; then
  say "installing docker.io"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq docker.io >/dev/null
fi
if ! docker info >/dev/null 2>&1; then
  say "starting dockerd (log: /var/log/dcrl-check-dockerd.log)"
  # nice: the check's containers inherit it and yield to whatever else this host runs.
  $SUDO sh -c 'nohup nice -n 10 dockerd >/var/log/dcrl-check-dockerd.log 2>&1 & echo $! >/run/dcrl-check-dockerd.pid'
  DOCKERD_STARTED=$(cat /run/dcrl-check-dockerd.pid)
  for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
  docker info >/dev/null 2>&1 || die "dockerd did not come up: see /var/log/dcrl-check-dockerd.log"
fi
if docker compose version >/dev/null 2>&1; then
  COMPOSE=(docker compose)
else
  if ! command -v docker-compose >/dev/null; then
    say "installing docker-compose (no compose plugin for this docker CLI)"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq docker-compose >/dev/null
  fi
  COMPOSE=(docker-compose)
fi
note "docker server / compose" "$(docker version -f '{{.Server.Version}}') / $("${COMPOSE[@]}" version --short 2>/dev/null || "${COMPOSE[@]}" version | head -1)"

# The Dockerfile's mounts need BuildKit: buildx where it is there, else a Docker 20.10-22 CLI with DOCKER_BUILDKIT=1
# (a newer CLI without buildx has no BuildKit client). Every docker on PATH is tried.
BUILD=()
while read -r cli; do
  if "$cli" buildx version >/dev/null 2>&1; then BUILD=("$cli" buildx build --load); break; fi
  major=$("$cli" version -f '{{.Client.Version}}' 2>/dev/null | cut -d. -f1)
  if [ -n "$major" ] && [ "$major" -lt 23 ] 2>/dev/null; then BUILD=(env DOCKER_BUILDKIT=1 "$cli" build); break; fi
done < <(type -ap docker)
[ ${#BUILD[@]} -gt 0 ] || die "no BuildKit builder: install docker-buildx (or use a docker CLI before 23 with DOCKER_BUILDKIT=1)"

# --- what this host can reach -------------------------------------------------------------------------------------
can_pull() { docker image inspect "$1" >/dev/null 2>&1 || timeout 300 docker pull -q "$1" >/dev/null 2>&1; }
reachable() {  # without curl: assume so
  ! command -v curl >/dev/null || timeout 30 curl -fsS -o /dev/null "$1" >/dev/null 2>&1
}

BUILD_ARGS=()
if can_pull "$PYTHON_BASE"; then
  note "base image" "$PYTHON_BASE (public)"
else
  # No registry: a minimal Debian bookworm from the Debian mirror apt already uses, imported as an image.
  if ! docker image inspect "$LOCAL_BASE" >/dev/null 2>&1; then
    t=$(date +%s.%N)
    mirror=${DCRL_CHECK_MIRROR:-$(
      { grep -hs '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list | { grep -v security || true; } \
          | awk '{ for (i = 2; i <= NF; i++) if ($i ~ /^https?:/) { print $i; exit } }'
        awk '/^URIs:/ { u = $2 } /^Suites:/ && / bookworm( |$)/ { print u }' /etc/apt/sources.list.d/*.sources 2>/dev/null
      } 2>/dev/null | head -1 || true)}
    mirror=${mirror:-http://deb.debian.org/debian}
    command -v debootstrap >/dev/null || {
      $SUDO apt-get update -qq
      DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq debootstrap >/dev/null
    }
    say "making $LOCAL_BASE with debootstrap from $mirror"
    rootfs=$(mktemp -d /tmp/dcrl-rootfs.XXXXXX)
    $SUDO debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >/tmp/dcrl-check-debootstrap.log 2>&1 \
      || die "debootstrap failed: /tmp/dcrl-check-debootstrap.log"
    $SUDO tar -C "$rootfs" -c . | docker import -c 'ENV LANG=C.UTF-8' - "$LOCAL_BASE" >/dev/null
    $SUDO rm -rf "$rootfs"
    note "base image made (debootstrap + import)" "$(elapsed "$t") s"
  fi
  note "base image" "$LOCAL_BASE ($PYTHON_BASE cannot be pulled)"
  BUILD_ARGS+=(--build-arg "BASE_IMAGE=$LOCAL_BASE")
fi

if reachable https://download.pytorch.org/whl/cpu/torch/; then
  note "torch" "PyTorch's CPU index"
else
  index=${DCRL_CHECK_PIP_INDEX_URL:-https://pypi.org/simple}
  BUILD_ARGS+=(--build-arg "TORCH_INDEX_URL=$index")
  # PyTorch's CPU index is out of reach: a CPU wheel on this host's disk, from pip's find-links (or
  # DCRL_CHECK_WHEELS), goes into the build as an image (the Dockerfile's WHEELS_IMAGE).
  dirs=${DCRL_CHECK_WHEELS:-${PIP_FIND_LINKS:-$({ pip config list 2>/dev/null || true; } | sed -n "s/^[a-z:]*\.find-links='\(.*\)'$/\1/p" | head -1)}}
  wheel=""
  for dir in $dirs; do
    dir=${dir#file://}
    found=$(find "$dir" -maxdepth 1 -name "torch-$TORCH_PIN+cpu-*.whl" 2>/dev/null | sort | head -1 || true)
    [ -n "$found" ] && { wheel=$found; break; }
  done
  if [ -n "$wheel" ]; then
    label=$(basename "$wheel")-$(stat -c %s "$wheel")
    if [ "$(docker image inspect -f '{{index .Config.Labels "dcrl.wheels"}}' "$LOCAL_WHEELS" 2>/dev/null)" != "$label" ]; then
      tar -C "$(dirname "$wheel")" -c "$(basename "$wheel")" | docker import -c "LABEL dcrl.wheels=$label" - "$LOCAL_WHEELS" >/dev/null
    fi
    BUILD_ARGS+=(--build-arg "WHEELS_IMAGE=$LOCAL_WHEELS")
    note "torch" "$(basename "$wheel") from $(dirname "$wheel"), other packages from $index"
  else
    note "torch" "from $index: no CPU wheel found on this host, so the CUDA build (several GB)"
  fi
  [ -n "${DCRL_CHECK_PIP_INDEX_URL:-}" ] && BUILD_ARGS+=(--build-arg "PIP_INDEX_URL=$DCRL_CHECK_PIP_INDEX_URL")
fi
ca=${DCRL_CHECK_CA:-${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}}
[ -s "$ca" ] && BUILD_ARGS+=(--secret "id=pip_cert,src=$ca")

# --- the image ----------------------------------------------------------------------------------------------------
say "building $IMAGE (log: /tmp/dcrl-check-build.log)"
t=$(date +%s.%N)
if ! "${BUILD[@]}" --progress=plain "${BUILD_ARGS[@]}" -t "$IMAGE" . >/tmp/dcrl-check-build.log 2>&1; then
  tail -30 /tmp/dcrl-check-build.log
  die "docker build failed"
fi
cached=$(awk '/^#[0-9]+ \[stage-1 +[0-9]+\/[0-9]+\] (RUN|COPY|WORKDIR)/ { step[$1] = 1; n++ }
  /^#[0-9]+ CACHED/ && ($1 in step) { c++ } END { printf "%d of %d", c, n }' /tmp/dcrl-check-build.log)
note "image build" "$(elapsed "$t") s ($cached steps cached; $(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{ printf "%.2f GB", $1 / 1e9 }'))"

FILES=(-f compose.yaml)
if can_pull "$ROUTER_IMAGE"; then
  note "router" "$ROUTER_IMAGE"
else
  FILES+=(-f compose.local.yaml)
  note "router" "dcrl router (compose.local.yaml: $ROUTER_IMAGE cannot be pulled)"
fi

# --- the secured deployment, in a folder of its own -----------------------------------------------------------------
WORK=$(mktemp -d /tmp/dcrl-compose-check.XXXXXX)
cp compose.yaml compose.local.yaml "$WORK"/
cd "$WORK"
export DCRL_ENV=$ENV_ID DCRL_PRESET=$PRESET
compose() { "${COMPOSE[@]}" -p "$PROJECT" "${FILES[@]}" "$@"; }

compose down -v --remove-orphans >/dev/null 2>&1 || true  # a run this check left, interrupted hard
# The init line of compose.yaml's header, run in the image; the files go to uid 1000, the image's user.
read -r -a init < <(sed -n 's/^#   dcrl secure init //p' compose.yaml)
docker run --rm -v "$WORK:/w" -w /w --user "$(id -u):$(id -g)" "$IMAGE" secure init "${init[@]}" >/dev/null
$SUDO chown 1000 secrets/{router,learner,curriculum,actor,monitor}.* secrets/passwords.txt

say "up: $ENV_ID, preset $PRESET, $(sed -n 's/^ *replicas: *//p' compose.yaml) actors"
T_UP=$(date +%s.%N)
compose up -d 2>&1 | sed 's/^/    /'
container() { compose ps -q "$1" | head -1; }
NETWORK=$(docker inspect -f '{{range $name, $_ := .NetworkSettings.Networks}}{{$name}}{{end}}' "$(container learner)")

# The monitor role's `dcrl status`, one JSON view every 2 s, in a container on the run's network.
S=$WORK/secrets
docker run -d --name "$MONITOR" --network "$NETWORK" \
  -v "$S/ca.pem:/run/secrets/ca.pem:ro" -v "$S/monitor.pem:/run/secrets/monitor.pem:ro" \
  -v "$S/monitor.key:/run/secrets/monitor.key:ro" -v "$S/monitor.json5:/run/secrets/monitor.json5:ro" \
  "$IMAGE" status --run compose --zenoh-config /run/secrets/monitor.json5 --json --interval 2 --wait 2 >/dev/null
view() { docker logs --tail 1 "$MONITOR" 2>/dev/null | grep '^{' || true; }
field() {  # field SERVICE KEY [VIEW]: one field of one service's row of the monitor's newest view
  { printf '%s' "${3:-$(view)}" | grep -oE "\"service\": \"$1\"[^}]*" | grep -oE "\"$2\": [^,}]*" | head -1 \
      | sed 's/.*: //'; } || true
}
fresh_steps() {  # the learner's env steps in the newest view if its status there is newer than $1 (epoch s), else 0
  local line ts v
  line=$(docker logs -t --tail 1 "$MONITOR" 2>/dev/null | grep ' {' || true)
  ts=$(date -d "${line%% *}" +%s.%N 2>/dev/null || echo 0)
  v=${line#* }
  awk -v ts="$ts" -v seen="$(field learner last_seen_seconds "$v")" -v since="$1" \
    -v steps="$(field learner env_steps "$v")" \
    'BEGIN { print (seen ~ /^[0-9.e-]+$/ && ts - seen > since && steps ~ /^[0-9]+$/) ? steps : 0 }'
}
learner_steps() { v=$(field learner env_steps); [ "$v" = null ] && v=""; echo "${v:-0}"; }
wait_for() {  # wait_for SECONDS DESCRIPTION COMMAND...: until the command succeeds
  local limit=$1 what=$2 start
  shift 2
  start=$(date +%s)
  until "$@"; do
    [ $(($(date +%s) - start)) -lt "$limit" ] || die "no $what within $limit s"
    sleep 2
  done
}
show() {
  v=$(view)
  say "  status: learner $(field learner env_steps "$v") env steps ($(field learner env_steps_per_second "$v" | cut -c1-5)/s)," \
    "actors $(field actor instances "$v") present, $(field actor env_steps "$v") env steps played," \
    "curriculum present $(field curriculum present "$v"), healthy $(printf '%s' "$v" | grep -oE '"healthy": [a-z]+' | sed 's/.*: //')"
}

learning() { [ "$(learner_steps)" -gt 0 ]; }
wait_for 600 "env step at the learner" learning
note "up -> first env steps at the learner" "$(elapsed "$T_UP") s"
show

# --- scale -------------------------------------------------------------------------------------------------------
say "scale: --scale actor=$ACTORS"
compose up -d --scale "actor=$ACTORS" 2>&1 | { grep -v 'up-to-date' || true; } | sed 's/^/    /'
t=$(date +%s.%N)
all_present() { [ "$(field actor instances)" = "$ACTORS" ]; }
wait_for 300 "$ACTORS actors in dcrl status" all_present
note "scale -> $ACTORS actors reporting" "$(elapsed "$t") s"
SCALED=$(elapsed "$T_UP")
v0=$(view); l0=$(field learner env_steps "$v0"); a0=$(field actor env_steps "$v0")
sleep 20
v1=$(view); l1=$(field learner env_steps "$v1"); a1=$(field actor env_steps "$v1")
show
# Each actor has at most 2 episodes in flight: its env steps go on only as the learner credits its episodes.
if [ "$(field actor instances "$v1")" != "$ACTORS" ] || [ "$l1" -le "$l0" ]; then
  die "the learner took no episodes after the scale"
fi
note "$ACTORS actors, 20 s: learner inserted / played" "$((l1 - l0)) / $((a1 - a0)) env steps (learner total $l1, actors $a1)"

# --- to the target --------------------------------------------------------------------------------------------------
say "training to test success $TARGET"
epochs() { docker logs "$(container learner)" 2>&1 | sed -n 's/.*epoch at \([0-9]*\) env steps: test success \([0-9.]*\).*/\1 \2/p'; }
reached() {
  local line
  line=$(epochs | awk -v t="$TARGET" '$2 >= t { print; exit }')
  [ -n "$line" ] && REACHED=$line
}
last_epochs=""
reached_or_report() {
  e=$(epochs | tail -1)
  [ -z "$e" ] || [ "$e" = "$last_epochs" ] || { last_epochs=$e; say "  epoch: $e"; }
  reached
}
wait_for "$TIMEOUT" "test success $TARGET" reached_or_report
TARGET_STEPS=${REACHED% *}
note "up -> test success $TARGET" "$(elapsed "$T_UP") s (${REACHED#* } at $TARGET_STEPS env steps; $ACTORS actors from $SCALED s)"
show

# --- the learner killed ---------------------------------------------------------------------------------------------
LEARNER=$(container learner)
restarts() { docker inspect -f '{{.RestartCount}}' "$LEARNER"; }
running() { [ "$(docker inspect -f '{{.State.Running}}' "$LEARNER")" = true ]; }
resumed_line() { docker logs --since "$1" "$LEARNER" 2>&1 | sed -n 's/.*resumed at \([0-9]*\) env steps.*/\1/p' | tail -1; }
goes_on() { [ "$(fresh_steps "$1")" -gt "$2" ]; }  # goes_on SINCE STEPS: a status after SINCE beyond STEPS

# `docker kill` stops a container by hand: Docker then does not apply its restart policy (documented), so the
# learner stays down until `docker start`, which resumes it like a restart would (--continue).
say "docker kill the learner"
before=$(learner_steps)
docker kill "$LEARNER" >/dev/null
sleep 10
if running; then die "docker kill: the learner came back by itself?"; fi
note "docker kill -> restarted by docker?" "no, as Docker documents (exit $(docker inspect -f '{{.State.ExitCode}}' "$LEARNER"), $(restarts) restarts after 10 s)"
since=$(date +%s)
t=$(date +%s.%N)
docker start "$LEARNER" >/dev/null
has_resumed() { [ -n "$(resumed_line "$since")" ]; }
wait_for 300 "resume after docker start" has_resumed
r=$(resumed_line "$since")
note "docker start -> resumed" "$(elapsed "$t") s, at $r env steps (it had $before)"

# A crash: the learner's process killed from outside (SIGKILL, like the kernel's OOM killer). The container exits
# 137 and `restart: on-failure` starts it again, with --continue.
wait_for 300 "env steps after the docker start" goes_on "$since" "$r"
say "SIGKILL to the learner's process (a crash)"
before=$(learner_steps)
n0=$(restarts)
since=$(date +%s)
t=$(date +%s.%N)
$SUDO kill -KILL "$(docker inspect -f '{{.State.Pid}}' "$LEARNER")"
restarted() { [ "$(restarts)" -gt "$n0" ] && running; }
wait_for 120 "restart by restart: on-failure" restarted
note "crash -> container restarted (on-failure)" "$(elapsed "$t") s (restart count $(restarts))"
wait_for 300 "resume after the crash" has_resumed
r=$(resumed_line "$since")
note "crash -> learner resumed from its checkpoint" "$(elapsed "$t") s, at $r env steps (it had $before)"
if [ "$r" -le 0 ] || [ "$r" -lt "$TARGET_STEPS" ]; then
  die "resumed at $r env steps, not from the checkpoint of $TARGET_STEPS"
fi
wait_for 300 "env steps after the crash" goes_on "$since" "$r"
note "crash -> env steps go on" "$(elapsed "$t") s: $(fresh_steps "$since") env steps (resumed at $r, not 0)"
show

# --- the run folder -----------------------------------------------------------------------------------------------
t=$(date +%s.%N)
rm -rf "$OUT/compose" && mkdir -p "$OUT"
if [ "${COMPOSE[*]}" = "docker compose" ]; then
  compose cp learner:/runs/compose "$OUT/compose"
else  # docker-compose 1.x has no cp: the same copy through the learner's container
  docker cp "$LEARNER:/runs/compose" "$OUT/compose"
fi
note "run folder copied out" "$(elapsed "$t") s: $OUT/compose ($(du -sh "$OUT/compose" | cut -f1), metrics.csv: $(($(wc -l <"$OUT/compose/metrics.csv") - 1)) epochs)"
cut -d, -f1-5 "$OUT/compose/metrics.csv" | sed 's/^/    /'
