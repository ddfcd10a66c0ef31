#!/usr/bin/env bash
# Smoke test of the Docker demo on a machine with no Docker engine and no container registry, from nothing:
#   1. tools: podman (own storage: overlay, or vfs where overlay cannot mount; runc), debootstrap, curl; installed
#      with apt-get when root and missing
#   2. base image: Debian of this machine's release, debootstrapped (scripts/docker-base.sh), unless already built
#   3. the image, from the repository's Dockerfile (torch's CPU wheel from a local wheelhouse)
#   4. without MPCU_TOKEN the container exits with the one-line error
#   5. the container, with a random MPCU_TOKEN, its three ports published on free loopback ports
#   6. HEALTHCHECK healthy; 401 on every port without the token; with it /healthz, the dashboard, /api/info,
#      the viser scene page, the rerun viewer page
#   7. a tiny train job (generate + train) through the API, with the token, to `succeeded`
# Everything this run started is removed at exit, whatever failed; the image cache stays for the next run.
#
# Environment:
#   MPCU_SMOKE_STATE        podman storage and cache (default /var/tmp/mpcu-docker-smoke); never the global one
#   MPCU_SMOKE_STORAGE_DRIVER  overlay or vfs (default: overlay when a probe mount of it works here, else vfs)
#   MPCU_SMOKE_FRESH=1      wipe that first (a build from nothing: base image, every layer)
#   MPCU_SMOKE_IMAGE        tag of the built image (default localhost/mpcu-lab:smoke)
#   MPCU_SMOKE_BASE_IMAGE   base image (default localhost/mpcu-base:<release>, built when missing)
#   MPCU_SMOKE_TORCH_WHEELS a folder with torch's CPU wheel (default: pip's find-links here, /opt/wheels)
#   MPCU_SMOKE_TORCH_INDEX_URL  or a pip index serving torch's CPU build, instead of a wheelhouse
#   MPCU_SMOKE_JOB_TIMEOUT  seconds the train job may take (default 600)
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$PWD"

t0=$SECONDS
t_step=$SECONDS
step_name=""
timings=()
say() { printf '[docker-smoke %4ds] %s\n' "$((SECONDS - t0))" "$*" >&2; }
step() {
    if [ -n "$step_name" ]; then timings+=("$(printf '%5ds  %s' "$((SECONDS - t_step))" "$step_name")"); fi
    step_name="$1"
    t_step=$SECONDS
    say "== $1"
}
die() { say "FAIL: $*"; exit 1; }

state="${MPCU_SMOKE_STATE:-/var/tmp/mpcu-docker-smoke}"
image="${MPCU_SMOKE_IMAGE:-localhost/mpcu-lab:smoke}"
# shellcheck source=/dev/null
suite="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
base="${MPCU_SMOKE_BASE_IMAGE:-localhost/mpcu-base:${suite:-bookworm}}"
torch_version="$(sed -n 's/.*"torch==\([0-9.]*\)".*/\1/p' scripts/setup.sh | head -n1)"
torch_version="${torch_version:-2.13.0}"
job_timeout="${MPCU_SMOKE_JOB_TIMEOUT:-600}"
# runc rejects rlimits above this machine's hard limits, and podman's defaults are higher.
ulimits=(--ulimit nofile=4096:4096 --ulimit nproc=4096:4096)

# podman on its own storage (set below: overlay where the kernel mounts it, else vfs), runc (crun refuses this
# machine's cgroup set-up), cgroupfs and file events (no systemd): the machine's containers configuration is untouched.
podman_opts=()
pm() { podman "${podman_opts[@]}" "$@"; }

container=""
notoken=""
volume=""
work=""
cleanup() {
    local status=$?
    trap - EXIT INT TERM
    if [ -n "$container" ]; then
        if [ "$status" != 0 ]; then
            say "container log (last 60 lines):"
            pm logs --tail 60 "$container" >&2 2>&1 || true
            pm exec "$container" sh -c 'tail -n 40 /data/jobs/*/log.txt' >&2 2>/dev/null || true
        fi
        pm rm --force --volumes --time 10 "$container" >/dev/null 2>&1 || true
    fi
    if [ -n "$notoken" ]; then pm rm --force --volumes "$notoken" >/dev/null 2>&1 || true; fi
    if [ -n "$volume" ]; then pm volume rm --force "$volume" >/dev/null 2>&1 || true; fi
    if [ -n "$work" ]; then rm -rf "$work"; fi
    if [ -n "$step_name" ]; then timings+=("$(printf '%5ds  %s' "$((SECONDS - t_step))" "$step_name")"); fi
    if [ "${#timings[@]}" -gt 0 ]; then
        say "timings:"
        printf '    %s\n' "${timings[@]}" >&2
    fi
    if [ "$status" = 0 ]; then say "PASS in $((SECONDS - t0)) s"; else say "FAILED (exit $status) after $((SECONDS - t0)) s"; fi
    exit "$status"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# ---------------------------------------------------------------------------------------------------------------
step "tools"
missing=()
command -v podman >/dev/null || missing+=(podman)
command -v runc >/dev/null || missing+=(runc)
command -v debootstrap >/dev/null || missing+=(debootstrap)
command -v curl >/dev/null || missing+=(curl)
command -v iptables >/dev/null || missing+=(iptables)
[ -d /usr/lib/cni ] || missing+=(containernetworking-plugins)
if [ "${#missing[@]}" -gt 0 ]; then
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
        die "missing: ${missing[*]} (install them, or run as root)"
    fi
    say "apt-get install ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y --no-install-recommends "${missing[@]}" >/dev/null \
        || { apt-get update >/dev/null && apt-get install -y --no-install-recommends "${missing[@]}" >/dev/null; } \
        || die "apt-get install ${missing[*]} failed"
fi
command -v python3 >/dev/null || die "python3 is missing"
[ "$(id -u)" = 0 ] || die "run as root: rootful podman on its own storage (and debootstrap for the base image)"
# One run at a time on this storage (a second waits); everything in it belongs to this script.
mkdir -p "$(dirname "$state")"
exec 9>"$state.lock"
flock 9
if [ "${MPCU_SMOKE_FRESH:-0}" = 1 ] && [ -d "$state" ]; then
    say "MPCU_SMOKE_FRESH=1: removing $state"
    for d in "$state"/*/storage; do
        [ -d "$d" ] || continue
        n="$(basename "$(dirname "$d")")"
        podman --root "$d" --runroot "$state/$n/run" --tmpdir "$state/$n/run/libpod" --storage-driver "$n" \
            --runtime runc --cgroup-manager cgroupfs --events-backend file system reset --force >/dev/null 2>&1 || true
    done
    rm -rf --one-file-system "$state"
fi
mkdir -p "$state"
driver="${MPCU_SMOKE_STORAGE_DRIVER:-}"
if [ -z "$driver" ]; then
    # overlay (fast, ~4 GB) if this kernel mounts it here; vfs (every layer a full copy: slow, ~10 GB) otherwise.
    driver=vfs
    probe="$(mktemp -d "$state/probe.XXXXXX")"
    mkdir "$probe/lower" "$probe/upper" "$probe/work" "$probe/merged"
    if mount -t overlay overlay -o "lowerdir=$probe/lower,upperdir=$probe/upper,workdir=$probe/work" "$probe/merged" \
            2>/dev/null; then
        umount "$probe/merged"
        driver=overlay
    fi
    rm -rf "$probe"
fi
store="$state/$driver"
podman_opts=(--root "$store/storage" --runroot "$store/run" --tmpdir "$store/run/libpod" --storage-driver "$driver"
             --runtime runc --cgroup-manager cgroupfs --events-backend file)
mkdir -p "$store/run/libpod"
work="$(mktemp -d "$state/tmp.XXXXXX")"
# Build containers an interrupted earlier build left behind would pin stale layers.
leftover="$(pm ps --all --external --format '{{.ID}} {{.Status}}' | awk '$2 == "Storage" { print $1 }')"
if [ -n "$leftover" ]; then
    say "removing $(wc -w <<< "$leftover") build containers left by an interrupted build"
    # shellcheck disable=SC2086 # one ID a word
    pm rm --force $leftover >/dev/null 2>&1 || true
fi
say "$(podman --version), $(runc --version | head -n1), $driver storage in $store"

# ---------------------------------------------------------------------------------------------------------------
step "base image $base"
if [[ "$base" == localhost/mpcu-base:* ]]; then
    want="$(bash scripts/docker-base.sh --stamp)"
    have="$(pm image inspect --format '{{index .Labels "mpcu.base"}}' "$base" 2>/dev/null || true)"
    if [ "$have" = "$want" ]; then
        say "up to date (label mpcu.base=$have)"
    else
        PODMAN_OPTS="${podman_opts[*]}" bash scripts/docker-base.sh "$base"
    fi
elif pm image exists "$base"; then
    say "present"
else
    die "base image $base is not in $state and no registry is reachable"
fi

# ---------------------------------------------------------------------------------------------------------------
step "torch $torch_version CPU wheel"
build_args=(--build-arg "BASE_IMAGE=$base" --build-arg "TORCH_VERSION=$torch_version")
if [ -n "${MPCU_SMOKE_TORCH_INDEX_URL:-}" ]; then
    build_args+=(--build-arg "TORCH_INDEX_URL=$MPCU_SMOKE_TORCH_INDEX_URL")
    say "from the index given in MPCU_SMOKE_TORCH_INDEX_URL"
else
    py_tag="cp311"   # the base image's Python: Debian 12's python3 is 3.11
    wheel=""
    for dir in ${MPCU_SMOKE_TORCH_WHEELS:-} ${PIP_FIND_LINKS:-} $(pip config get global.find-links 2>/dev/null || true) /opt/wheels; do
        dir="${dir#file://}"
        [ -d "$dir" ] || continue
        for candidate in "$dir"/torch-"$torch_version"+cpu-"$py_tag"-"$py_tag"-*linux*_"$(uname -m)".whl; do
            if [ -f "$candidate" ]; then wheel="$candidate"; break 2; fi
        done
    done
    [ -n "$wheel" ] || die "no torch-$torch_version+cpu $py_tag wheel found; set MPCU_SMOKE_TORCH_WHEELS=DIR or MPCU_SMOKE_TORCH_INDEX_URL"
    # The wheelhouse travels as an image holding the wheel at / (podman's build contexts cannot replace a stage);
    # the Dockerfile bind-mounts it, so the wheel never lands in a layer of the lab image.
    wheels_image="localhost/mpcu-torch-wheels:$torch_version"
    stamp="$(basename "$wheel"):$(stat -c %s "$wheel")"
    if [ "$(pm image inspect --format '{{index .Labels "mpcu.wheel"}}' "$wheels_image" 2>/dev/null)" != "$stamp" ]; then
        say "importing $wheel as $wheels_image"
        tar -C "$(dirname "$wheel")" -cf - "$(basename "$wheel")" \
            | pm import --quiet --change "LABEL mpcu.wheel=$stamp" - "$wheels_image" >/dev/null
    else
        say "$wheels_image holds $(basename "$wheel")"
    fi
    build_args+=(--build-arg "TORCH_WHEELS_IMAGE=$wheels_image")
fi

# ---------------------------------------------------------------------------------------------------------------
step "image $image (podman build, nice 19)"
build_log="$store/build.log"
if ! nice -n 19 podman "${podman_opts[@]}" build --format docker --pull=never --layers "${ulimits[@]}" \
        "${build_args[@]}" --tag "$image" --file Dockerfile "$repo" > "$build_log" 2>&1; then
    tail -n 40 "$build_log" >&2
    die "podman build failed (log: $build_log)"
fi
say "$(grep -c -e '--> Using cache' "$build_log" || true) of $(grep -c -E '^\[[0-9]+/[0-9]+\] STEP' "$build_log" || true) build steps from the cache"
# Drop the untagged layers of earlier builds (vfs stores each one whole), keep this build's (the next run's cache).
keep="$(grep -oE -e '^--> (Using cache )?[0-9a-f]{11,}' "$build_log" | grep -oE '[0-9a-f]{11,}$' | cut -c1-11 | sort -u)"
for pass in 1 2 3; do
    stale=()
    while read -r id repo_name; do
        [ "$repo_name" = "<none>" ] || continue
        grep -qx "${id:0:11}" <<< "$keep" || stale+=("$id")
    done < <(pm images --all --noheading --format '{{.ID}} {{.Repository}}')
    [ "${#stale[@]}" -gt 0 ] || break
    [ "$pass" = 1 ] && say "removing ${#stale[@]} stale cache layers"
    pm rmi "${stale[@]}" >/dev/null 2>&1 || true
done
say "image size: $(pm images --format '{{.Size}}' "$image" | head -n1)"
[ "$(pm image inspect --format '{{.Config.User}}' "$image")" != "" ] || die "the image sets no USER"
pm image inspect --format '{{.Config.Healthcheck.Test}}' "$image" | grep -q healthz || die "the image has no HEALTHCHECK on /healthz"

# ---------------------------------------------------------------------------------------------------------------
step "no token: mpcu serve refuses"
set +e
notoken="mpcu-smoke-notoken-$$"
pm run --name "$notoken" --pull=never --no-healthcheck "${ulimits[@]}" "$image" \
    >/dev/null 2>"$work/notoken.err"
code=$?
set -e
# podman's own log lines (time="..." level=...) are not the container's output
err="$(grep -v -E '^time="[^"]*" level=' "$work/notoken.err" || true)"
pm rm --force --volumes "$notoken" >/dev/null 2>&1 || true
notoken=""
say "exit $code, stderr: $err"
[ "$code" = 2 ] || die "expected exit status 2 without MPCU_TOKEN, got $code"
[[ "$err" == "mpcu: error:"*"MPCU_TOKEN"*"MPCU_ALLOW_OPEN=1"* ]] || die "expected the one-line MPCU_TOKEN error"
[ "$(printf '%s\n' "$err" | wc -l)" = 1 ] || die "the error is not one line"

# ---------------------------------------------------------------------------------------------------------------
step "run the container"
read -r p_api p_scene p_web < <(python3 -c '
import socket
socks = [socket.socket() for _ in range(3)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
')
token="$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')"
container="mpcu-smoke-$$"
volume="mpcu-smoke-data-$$"
pm volume create "$volume" >/dev/null
# The token goes in through the environment of this podman process (-e NAME without a value), not its arguments.
# No healthcheck timer (podman would ask systemd for one): the smoke test runs the image's HEALTHCHECK itself.
MPCU_TOKEN="$token" pm run --detach --name "$container" --pull=never --health-interval disable "${ulimits[@]}" \
    -e MPCU_TOKEN -v "$volume:/data" \
    -p "127.0.0.1:$p_api:8000" -p "127.0.0.1:$p_scene:8080" -p "127.0.0.1:$p_web:9090" \
    "$image" >/dev/null 2>"$work/run.err" || { cat "$work/run.err" >&2; die "podman run failed"; }
say "container $container: api 127.0.0.1:$p_api, scene :$p_scene, rerun web (and its read-only stream) :$p_web"
[ "$(pm exec "$container" id -u)" != 0 ] || die "the lab runs as root"

step "wait for HEALTHCHECK healthy"
deadline=$((SECONDS + 180))
until pm healthcheck run "$container" >/dev/null 2>&1; do
    [ "$(pm inspect --format '{{.State.Running}}' "$container")" = true ] || die "the container exited"
    [ "$SECONDS" -lt "$deadline" ] || die "not healthy within 180 s"
    sleep 2
done
say "healthy after $((SECONDS - t_step)) s"

# ---------------------------------------------------------------------------------------------------------------
step "pages"
api="http://127.0.0.1:$p_api"
get() { curl --silent --show-error --fail --max-time 20 "$@"; }
auth=(-H "Authorization: Bearer $token")
# With a token every port needs it: each answers 401 without it.
status_of() { curl --silent --output /dev/null --write-out '%{http_code}' --max-time 20 "$@"; }
for url in "$api/api/info" "$api/api/jobs" "http://127.0.0.1:$p_scene/" "http://127.0.0.1:$p_web/"; do
    code="$(status_of "$url")"
    [ "$code" = 401 ] || die "$url without the token answered $code, not 401"
done
say "without the token: 401 on the API, the scene and the rerun viewer"
body="$(get "$api/healthz")"; [[ "$body" == *'"ok"'* ]] || die "/healthz: $body"; say "/healthz: $body"
body="$(get "$api/")"; [[ "$body" == *"<html"* && "$body" == *"MPCu"* ]] || die "/ is not the dashboard"; say "/: dashboard (${#body} bytes)"
get --output /dev/null "$api/static/app.js" || die "/static/app.js"; say "/static/app.js: 200"
info="$(get "${auth[@]}" "$api/api/info")"
rerun_url="$(python3 -c 'import json, sys; print(json.loads(sys.argv[1])["rerun_web_url"] or "")' "$info")"
[[ "$rerun_url" == "http://127.0.0.1:9090/"* ]] || die "/api/info rerun_web_url is '$rerun_url' (expected the 127.0.0.1 link host)"
say "/api/info: rerun_web_url $rerun_url"
scene_url="$(python3 -c 'import json, sys; print(json.loads(sys.argv[1]).get("scene_url") or "")' "$info")"
[ "$scene_url" = "http://127.0.0.1:8080/" ] || die "/api/info scene_url is '$scene_url' (expected http://127.0.0.1:8080/)"
say "/api/info: scene_url $scene_url"
deadline=$((SECONDS + 60))
until body="$(get "${auth[@]}" "http://127.0.0.1:$p_scene/" 2>&1)"; do
    [ "$SECONDS" -lt "$deadline" ] || die "viser scene (container port 8080): $body"
    sleep 2
done
[[ "$body" == *"<html"* || "$body" == *"<!DOCTYPE"* || "$body" == *"<!doctype"* ]] || die "the scene page is not HTML"
say "viser scene page: ${#body} bytes"
body="$(get "${auth[@]}" "http://127.0.0.1:$p_web/")"
[[ "$body" == *"<html"* || "$body" == *"<!DOCTYPE"* || "$body" == *"<!doctype"* ]] || die "the rerun viewer page is not HTML"
say "rerun web viewer page: ${#body} bytes"

# ---------------------------------------------------------------------------------------------------------------
step "train job through the API"
job='{"kind": "train", "config": {"env": "tower2d", "n": 200, "steps": 50, "curiosity_steps": 50, "batch_size": 128, "eval_every": 25}}'
code="$(curl --silent --output "$work/post.json" --write-out '%{http_code}' --max-time 20 -H 'Content-Type: application/json' \
        -d "$job" "$api/api/jobs")"
[ "$code" = 401 ] || die "POST /api/jobs without the token answered $code, not 401"
say "without the token: 401"
response="$(get -H "Authorization: Bearer $token" -H 'Content-Type: application/json' -d "$job" "$api/api/jobs")"
job_id="$(python3 -c 'import json, sys; print(json.loads(sys.argv[1])["id"])' "$response")"
say "job $job_id queued"
deadline=$((SECONDS + job_timeout))
last=""
while :; do
    job_json="$(get "${auth[@]}" "$api/api/jobs/$job_id")"
    read -r status phase progress < <(python3 -c '
import json, sys
j = json.loads(sys.argv[1])
p = j["progress"]
print(j["status"], p.get("phase") or "-", "%s/%s" % (p.get("step", 0), p.get("total", 0)))' "$job_json")
    if [ "$status $phase" != "$last" ]; then say "  $status $phase $progress"; last="$status $phase"; fi
    case "$status" in
        succeeded) break ;;
        failed|cancelled|interrupted) say "$job_json"; die "the job ended $status" ;;
    esac
    [ "$SECONDS" -lt "$deadline" ] || die "the job did not finish within $job_timeout s"
    sleep 2
done
artifacts="$(get "${auth[@]}" "$api/api/jobs/$job_id/artifacts")"
for name in model.pt recording.rrd; do
    [[ "$artifacts" == *"\"$name\""* ]] || die "artifact $name missing: $artifacts"
done
say "succeeded in $((SECONDS - t_step)) s; artifacts include model.pt, recording.rrd"
