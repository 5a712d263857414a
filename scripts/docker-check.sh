#!/usr/bin/env bash
# The container stack for real, end to end: build the image, bring up docker/compose.yaml
# (router and the five services), wait for every health check, see a player's hit on the
# bus from the host (`aifpong echo`), kill one service's process and see the container
# restarted, healthy and playing again, then tear it all down (also on failure).
#
#   scripts/docker-check.sh [--fresh] [--base IMAGE] [--zenohd]
#
#   --fresh        remove the images and the build cache first: every step from nothing
#                  (.ci/run uses it)
#   --base IMAGE   build on IMAGE (e.g. python:3.11-slim where it can be pulled) instead of
#                  a Debian bookworm made here by debootstrap (docker/base.sh)
#   --zenohd       the router from eclipse/zenoh as compose.yaml has it, not `aifpong
#                  router` from our image (docker/compose.router.yaml)
#
# Root (or sudo): what is missing is installed with apt (docker.io, docker-compose,
# debootstrap, ca-certificates) and dockerd is started when none answers (and stopped at
# the end), with its default storage driver, else without iptables, else on vfs. The build
# runs with --network host and the host's CA bundle as a BuildKit secret (CA_BUNDLE,
# default Debian's), so pip reaches the package index through an intercepting proxy;
# HTTP(S)_PROXY are passed on when set. The host port is AIFPONG_PORT, else 7447 when
# free, else any free one. Logs go to runs/docker-check-<time>/. The images are kept (the
# next run reuses their layers, and `docker compose up` works after it); containers and
# the network are removed.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
repo="$PWD"

fresh=0
base=""
router=aifpong
while (($#)); do
    case "$1" in
        --fresh) fresh=1 ;;
        --base)
            base="${2:?--base needs an image}"
            shift
            ;;
        --zenohd) router=zenohd ;;
        -h | --help)
            sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d; s/^# \{0,1\}//'
            exit 0
            ;;
        *)
            echo "docker-check: unknown argument $1 (see --help)" >&2
            exit 2
            ;;
    esac
    shift
done

project=aifpong-check            # compose project: never a user's `aifpong` stack
image=aifpong:latest             # what docker/compose.yaml runs
default_base=aifpong-base:bookworm
# The services docker/compose.yaml starts by default, each with a health check
# (tests/test_docker.py holds this list to the file), and the one killed.
services=(physics camera sensory proprio intero)
victim=proprio
ca_bundle="${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}"
health_timeout=240  # s: start_period 60 s, and an engine before 25 checks every 30 s
hit_timeout=120     # s: serves come every few seconds

started=$(date +%s)
run="$repo/runs/docker-check-$(date -u +%Y%m%d-%H%M%S)"
mkdir -p "$run"
dockerd_pid=""
stack_up=0
declare -A ids=()
timings=()

log() { printf '%s docker-check: %s\n' "$(date -u +%H:%M:%S)" "$*" >&2; }
die() {
    log "FAILED: $*"
    exit 1
}
as_root() {
    if [[ $(id -u) -eq 0 ]]; then
        "$@"
    elif command -v sudo >/dev/null; then
        sudo "$@"
    else
        die "not root and no sudo: cannot run $1"
    fi
}
step_start=$started
step() { # the previous step's time, then the next one's name (none: the last)
    local now
    now=$(date +%s)
    if [[ -n ${step_name:-} ]]; then timings+=("$step_name $((now - step_start)) s"); fi
    step_name="${1:-}"
    step_start=$now
    if [[ -n $step_name ]]; then log "== $1"; fi
}

# --- teardown, on every exit ----------------------------------------------------------------

cleanup() {
    local status=$? id
    trap - EXIT INT TERM
    step "teardown"
    if ((stack_up)); then
        if ((status != 0)); then
            log "the stack at the failure (logs in $run/containers.log):"
            compose ps >&2 || true
            compose logs --no-color --timestamps >"$run/containers.log" 2>&1 || true
            for id in "${services[@]}"; do
                echo "--- $id: the last lines of its log, its last health checks" >&2
                compose logs --no-color --tail 10 "$id" >&2 || true
                if [[ -n ${ids[$id]:-} ]]; then
                    docker inspect -f '{{if .State.Health}}{{range .State.Health.Log}}{{.End}} exit {{.ExitCode}} {{.Output}}{{println}}{{end}}{{end}}' \
                        "${ids[$id]}" | sed '/^$/d' | tail -n 3 >&2 || true
                fi
            done
            # The load a health check's timeout and the services' rates depend on.
            log "load average $(cut -d' ' -f1-3 /proc/loadavg) on $(nproc) cores"
        fi
        log "tearing down: containers and network of $project"
        compose down --remove-orphans --timeout 10 >>"$run/compose.log" 2>&1 ||
            log "compose down failed (see $run/compose.log)"
        if [[ -n $(docker ps -aq --filter "label=com.docker.compose.project=$project") ]]; then
            log "containers of $project left: removing them"
            docker ps -aq --filter "label=com.docker.compose.project=$project" |
                xargs -r "$docker_bin" rm -f >/dev/null || true
            if ((status == 0)); then status=1; fi
        fi
        if docker network inspect "${project}_default" >/dev/null 2>&1; then
            log "the network ${project}_default is left: removing it"
            docker network rm "${project}_default" >/dev/null || true
            if ((status == 0)); then status=1; fi
        fi
    fi
    if [[ -n $dockerd_pid ]]; then
        log "stopping the dockerd this run started (pid $dockerd_pid)"
        as_root kill -TERM "$dockerd_pid" 2>/dev/null || true
        for _ in $(seq 60); do
            [[ -d /proc/$dockerd_pid ]] || break
            sleep 0.5
        done
        if [[ -d /proc/$dockerd_pid ]]; then
            log "dockerd still runs after 30 s: SIGKILL"
            as_root kill -KILL "$dockerd_pid" 2>/dev/null || true
        fi
    fi
    step
    local line
    for line in "${timings[@]}"; do log "   $line"; done
    if ((status == 0)); then
        log "PASSED in $(($(date +%s) - started)) s (logs in $run)"
    else
        log "FAILED (exit $status) after $(($(date +%s) - started)) s (logs in $run)"
    fi
    exit "$status"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# --- what the check needs ---------------------------------------------------------------------

step "packages"
missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
command -v docker-compose >/dev/null || missing+=(docker-compose)
if [[ -z $base ]]; then command -v debootstrap >/dev/null || missing+=(debootstrap); fi
[[ -s $ca_bundle ]] || missing+=(ca-certificates)
python3 -c 'import yaml' 2>/dev/null || missing+=(python3-yaml)
command -v pgrep >/dev/null || missing+=(procps)
if ((${#missing[@]})); then
    command -v apt-get >/dev/null || die "missing ${missing[*]} and no apt-get to install them"
    log "installing ${missing[*]}"
    as_root apt-get update >"$run/apt.log" 2>&1 || die "apt-get update failed (see $run/apt.log)"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        "${missing[@]}" >>"$run/apt.log" 2>&1 || die "apt-get install failed (see $run/apt.log)"
fi
# Debian's client where there is one: it matches Debian's daemon and builds with BuildKit
# by itself (a newer client without the buildx plugin has only the legacy builder, which
# knows no build secrets).
docker_bin="$(command -v /usr/bin/docker || command -v docker || true)"
[[ -n $docker_bin ]] || die "no docker client"
docker() { "$docker_bin" "$@"; }
log "docker client $docker_bin ($(docker version -f '{{.Client.Version}}' 2>/dev/null | head -n 1 || true))"
log "$(docker-compose version --short 2>/dev/null | sed 's/^/docker-compose /')"

step "daemon"
if docker info >/dev/null 2>&1; then
    log "a daemon answers already; using it"
else
    # A dockerd that died leaves its pid file, and the next one refuses to start.
    if [[ -s /var/run/docker.pid && ! -d /proc/$(cat /var/run/docker.pid) ]]; then
        as_root rm -f /var/run/docker.pid
    fi
    for flags in "" "--iptables=false" "--storage-driver=vfs" "--storage-driver=vfs --iptables=false"; do
        log "starting dockerd ${flags:-(default flags)}"
        echo "=== dockerd $flags" >>"$run/dockerd.log"
        # Not through as_root: $! must be dockerd's (or sudo's, which passes signals on).
        sudo=()
        if [[ $(id -u) -ne 0 ]]; then sudo=(sudo); fi
        # shellcheck disable=SC2086 # the flags are words
        "${sudo[@]}" dockerd $flags >>"$run/dockerd.log" 2>&1 &
        dockerd_pid=$!
        for _ in $(seq 60); do
            if docker info >/dev/null 2>&1 || [[ ! -d /proc/$dockerd_pid ]]; then break; fi
            sleep 0.5
        done
        if docker info >/dev/null 2>&1; then break; fi
        as_root kill -TERM "$dockerd_pid" 2>/dev/null || true
        wait "$dockerd_pid" 2>/dev/null || true
        dockerd_pid=""
        tail -n 3 "$run/dockerd.log" | sed 's/^/  dockerd: /' >&2
    done
    [[ -n $dockerd_pid ]] || die "dockerd did not start with any flags (see $run/dockerd.log)"
fi
log "engine $(docker info -f '{{.ServerVersion}}, storage {{.Driver}}, cgroup {{.CgroupVersion}}')"

step "the vision model"
if [[ ! -x .venv/bin/aifpong ]]; then
    log "no .venv: making it (the project alone)"
    [[ -x .venv/bin/python ]] || "$(command -v python3.11 || command -v python3)" -m venv .venv
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -e . ||
        die "installing the project into .venv failed"
fi
# sensory reads .cache/vision_model.npz (mounted read-only); trained here when it is
# missing or was trained under another configuration, as `up` does.
.venv/bin/python -c '
from aifpong.vision import ensure_default_model
from shared.config import load_config
ensure_default_model(load_config(), progress=False)
' 2>&1 | sed 's/^/  /' >&2 || die "no vision model (aifpong vision train)"
log ".cache/vision_model.npz: $(stat -c '%s bytes, %y' .cache/vision_model.npz | cut -d. -f1)"

# --- the image -------------------------------------------------------------------------------

if ((fresh)); then
    step "from nothing"
    remove=("$image")
    [[ -n $base ]] || remove+=("$default_base")
    for tag in "${remove[@]}"; do
        if docker image inspect "$tag" >/dev/null 2>&1; then
            docker rmi -f "$tag" >/dev/null
            log "removed $tag"
        fi
    done
    docker builder prune -af >/dev/null 2>&1 || true
    log "build cache emptied"
fi

if [[ -z $base ]]; then
    step "base image"
    base=$default_base
    if docker image inspect "$base" >/dev/null 2>&1; then
        log "$base is there already (--fresh makes it anew)"
    else
        log "debootstrap bookworm (minbase, python3, python3-venv) -> $base"
        as_root env DOCKER="$docker_bin" docker/base.sh "$base" 2>&1 | sed 's/^/  /' >&2 ||
            die "making the base image failed"
    fi
fi

step "build"
build_args=(--build-arg "BASE=$base")
for variable in HTTP_PROXY HTTPS_PROXY NO_PROXY http_proxy https_proxy no_proxy; do
    # Docker's predefined proxy arguments: used by the build, kept out of the image's history.
    if [[ -n ${!variable:-} ]]; then build_args+=(--build-arg "$variable"); fi
done
secret=()
if [[ -s $ca_bundle ]]; then secret=(--secret "id=ca_bundle,src=$ca_bundle"); fi
build() {
    DOCKER_BUILDKIT=1 docker build --network host --progress plain "${secret[@]}" \
        "${build_args[@]}" -f docker/Dockerfile -t "$image" . >>"$run/build.log" 2>&1
}
log "docker build on $base -> $image (log: $run/build.log)"
previous=$(docker image inspect -f '{{.Id}}' "$image" 2>/dev/null || true)
if ! build; then
    # Once more for a download cut short: the layers built already are cached.
    tail -n 5 "$run/build.log" | sed 's/^/  /' >&2
    log "the build failed; once more"
    if ! build; then
        tail -n 40 "$run/build.log" >&2
        die "docker build failed twice"
    fi
fi
log "built $image: $(docker image inspect -f '{{.Id}} {{.Size}}' "$image" | awk '{printf "%s, %.0f MB", substr($1, 8, 12), $2 / 1e6}')"
# The image this one replaced, untagged now: removed unless something still uses it.
if [[ -n $previous && $previous != "$(docker image inspect -f '{{.Id}}' "$image")" ]]; then
    if docker rmi "$previous" >/dev/null 2>&1; then
        log "removed the previous $image (${previous:7:12})"
    fi
fi

# --- the stack -------------------------------------------------------------------------------

step "up"
if [[ -n ${AIFPONG_PORT:-} ]]; then
    port=$AIFPONG_PORT
else
    # 7447 when it is free, else one the kernel picks.
    port=$(python3 -c '
import socket
for port in (7447, 0):
    with socket.socket() as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            continue
        print(s.getsockname()[1])
        break
')
fi
export AIFPONG_PORT=$port
python3 docker/compose_v1.py docker/compose.yaml >"$run/compose.v1.yaml" ||
    die "cannot read docker/compose.yaml"
compose_files=(-f "$run/compose.v1.yaml")
if [[ $router == aifpong ]]; then compose_files+=(-f "$repo/docker/compose.router.yaml"); fi
compose() {
    docker-compose -p "$project" --project-directory "$repo/docker" "${compose_files[@]}" "$@"
}
compose config -q || die "compose rejects the file (see $run/compose.v1.yaml)"
compose down --remove-orphans --timeout 10 >>"$run/compose.log" 2>&1 || true # a run cut short
stack_up=1
log "router: $router, on host port $port; load average $(cut -d" " -f1-3 /proc/loadavg) on $(nproc) cores"
compose up -d --no-build >>"$run/compose.log" 2>&1 || {
    tail -n 20 "$run/compose.log" >&2
    die "compose up failed"
}
for name in router "${services[@]}"; do
    ids[$name]=$(docker ps -aq --filter "label=com.docker.compose.project=$project" \
        --filter "label=com.docker.compose.service=$name")
    [[ -n ${ids[$name]} ]] || die "no container for $name"
done

state() { # STATUS/HEALTH RESTARTS of a container
    docker inspect -f '{{.State.Status}}/{{if .State.Health}}{{.State.Health.Status}}{{else}}-{{end}} {{.RestartCount}}' "$1"
}

wait_healthy() { # TIMEOUT NAME...: every named container running and healthy
    local deadline=$(($(date +%s) + $1)) name report all health restarts last=""
    shift
    while :; do
        report="" all=1
        for name in "$@"; do
            read -r health restarts <<<"$(state "${ids[$name]}")"
            report+=" $name=${health#running/}"
            if ((restarts > 0)); then report+="(restarts $restarts)"; fi
            [[ $health == running/healthy ]] || all=0
        done
        if [[ $report != "$last" ]]; then
            log "  $(($(date +%s) - step_start)) s:$report"
            last=$report
        fi
        ((all)) && return 0
        (($(date +%s) < deadline)) || return 1
        sleep 2
    done
}

step "health"
wait_healthy "$health_timeout" "${services[@]}" ||
    die "not every service healthy within $health_timeout s"
[[ $(state "${ids[router]}") == running/* ]] || die "the router is not running"

player_hit() { # LABEL: wait for the player's hit on the scoreboard, seen from the host
    local out
    out=$(timeout $((hit_timeout + 30)) .venv/bin/aifpong echo physics/score \
        --connect "tcp/127.0.0.1:$port" --json --duration "$hit_timeout" \
        2>>"$run/echo.log" | python3 -c '
import json, sys
for line in sys.stdin:
    event = json.loads(line)
    if event.get("kind") == "hit" and event.get("side") == "player":
        print("serve %(serve)s at t=%(t).1f s, score %(score_player)s:%(score_opponent)s" % event)
        sys.exit(0)
sys.exit(1)
') || return 1
    log "$1: the player hit the ball ($out)"
}

step "a hit"
player_hit "from the host, tcp/127.0.0.1:$port" ||
    die "no player hit on physics/score within $hit_timeout s"

step "kill $victim"
read -r _ restarts_before <<<"$(state "${ids[$victim]}")"
init_pid=$(docker inspect -f '{{.State.Pid}}' "${ids[$victim]}")
# compose's `init: true`: the container's pid 1 is docker-init, the service its child.
# SIGKILL to the service, as a crash or the OOM killer would (`docker kill` counts as a
# stop by hand: no restart policy restarts that).
main_pid=$(pgrep -P "$init_pid" | head -n 1)
[[ -n $main_pid ]] || die "no service process under the container's init ($init_pid)"
log "SIGKILL to $victim's process $main_pid ($(tr '\0' ' ' </proc/"$main_pid"/cmdline | cut -c1-60))"
as_root kill -KILL "$main_pid"
deadline=$(($(date +%s) + 60))
until read -r _ restarts <<<"$(state "${ids[$victim]}")" && ((restarts > restarts_before)); do
    (($(date +%s) < deadline)) || die "$victim not restarted within 60 s"
    sleep 1
done
log "$victim restarted by its restart policy (restarts $restarts_before -> $restarts)"
wait_healthy "$health_timeout" "$victim" ||
    die "$victim not healthy again within $health_timeout s"
wait_healthy 0 "${services[@]}" || die "a service fell over while $victim restarted"
player_hit "after the restart" || die "no player hit within $hit_timeout s after the restart"

# The bus as the monitor sees it, for the record (not a condition of the check).
if timeout 60 .venv/bin/aifpong monitor --once --json --connect "tcp/127.0.0.1:$port" \
    >"$run/monitor.json" 2>>"$run/echo.log"; then
    python3 - "$run/monitor.json" <<'PY' 2>/dev/null | while read -r line; do log "monitor: $line"; done || true
import json, sys
snapshot = json.load(open(sys.argv[1]))
rates = ", ".join(
    f"{name} {view['rate_hz']:.0f} Hz" if view.get("rate_hz") else f"{name} -"
    for name, view in sorted(snapshot["services"].items())
)
print(f"rates: {rates}")
game = snapshot.get("game") or {}
rate = game.get("hit_rate")
print(f"score {game.get('score')}, hit rate {'-' if rate is None else f'{rate:.0%}'}")
PY
fi
