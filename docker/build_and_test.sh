#!/usr/bin/env bash
# Build the ispa image without a Docker engine and test it for real:
#
#   1. base   debootstrap --variant=minbase bookworm from Debian's own packages, configured
#             like the registry's bookworm-slim; cached as build/container/bookworm-minbase.tar
#   2. import the tarball becomes the local image localhost/ispa-base:bookworm
#   3. build  buildah build --isolation chroot --storage-driver vfs of docker/Dockerfile
#             with BASE=localhost/ispa-base:bookworm (layers cached between runs)
#   4. run    ispa-server inside the image with `buildah run --isolation chroot` (it shares
#             the host's network namespace, so it listens on a loopback port)
#   5. check  the image's own HEALTHCHECK command, run inside the image; health, one Align
#             and a /metrics scrape from the host with the client SDK; RSS; SIGTERM drain
#
# Needs root and: apt-get install buildah debootstrap. Heavy steps run under
# `nice -n 19 ionice -c3` (ISPA_NICE= disables). Every buildah call uses a private store
# under build/container/ (--root/--runroot), never the machine's /var/lib/containers.
#
#   docker/build_and_test.sh                 # build + test; prints a timing table
#   ISPA_REFRESH_BASE=1 docker/build_and_test.sh   # debootstrap a fresh base first
#   ISPA_NO_CACHE=1 docker/build_and_test.sh       # rebuild every image layer
#   ISPA_SKIP_BUILD=1 docker/build_and_test.sh     # test the image built last time
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
WORK=${ISPA_CONTAINER_DIR:-$REPO/build/container}
IMAGE=${ISPA_IMAGE:-localhost/ispa:dev}
BASE_IMAGE=localhost/ispa-base:bookworm
BASE_TAR=$WORK/bookworm-minbase.tar
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
read -r -a NICE <<<"${ISPA_NICE-nice -n 19 ionice -c3}"
BUILDAH=(buildah --root "$WORK/storage" --runroot "$WORK/run" --storage-driver vfs)
export BUILDAH_ISOLATION=chroot

if [[ -n ${PYTHON:-} ]]; then PY=$PYTHON
elif [[ -x $REPO/.venv/bin/python ]]; then PY=$REPO/.venv/bin/python
else PY=python3; fi
export PYTHONPATH=$REPO/client:$REPO/server${PYTHONPATH:+:$PYTHONPATH}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
"$PY" -c 'import ispa_client, ispa_pose.rendering' 2>/dev/null \
    || { echo "build_and_test: $PY cannot import ispa_client and ispa_server (make venv, or set PYTHON=)" >&2; exit 1; }

TIMES=()
now() { date +%s.%N; }
since() { awk -v a="$(now)" -v b="$1" 'BEGIN { printf "%.1f", a - b }'; }
timed() {  # timed NAME command...: run it and record its wall time
    local name=$1 t0 rc=0
    shift
    t0=$(now)
    "$@" || rc=$?
    TIMES+=("$(printf '%-34s %8s s' "$name" "$(since "$t0")")")
    return $rc
}
say() { printf '\n== %s\n' "$*"; }
die() { printf 'build_and_test: %s\n' "$*" >&2; exit 1; }

for tool in buildah debootstrap; do
    command -v "$tool" >/dev/null || die "$tool is missing: apt-get install -y buildah debootstrap"
done
[[ $(id -u) = 0 ]] || die "needs root (buildah with chroot isolation, debootstrap)"
mkdir -p "$WORK"

# --- 1. base root filesystem ---------------------------------------------------------
make_base_tarball() {
    local root=$WORK/rootfs
    rm -rf "$root"
    "${NICE[@]}" debootstrap --variant=minbase bookworm "$root" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
        || { tail -20 "$WORK/debootstrap.log"; die "debootstrap failed (log: $WORK/debootstrap.log)"; }
    # Configure it like the registry's debian:bookworm-slim: updates and security
    # sources, no recommends, no documentation, empty package lists.
    rm -f "$root/etc/apt/sources.list"
    cat >"$root/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $MIRROR
Suites: bookworm bookworm-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: http://deb.debian.org/debian-security
Suites: bookworm-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    cat >"$root/etc/apt/apt.conf.d/docker-no-recommends" <<'EOF'
APT::Install-Recommends "false";
APT::Install-Suggests "false";
EOF
    cat >"$root/etc/dpkg/dpkg.cfg.d/docker-excludes" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
EOF
    find "$root/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete
    rm -rf "$root"/usr/share/{man,info}/* "$root"/var/lib/apt/lists/* \
        "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb "$root"/var/log/*.log
    # /dev, /proc and /sys are provided by the runtime; device nodes stay out of layers.
    "${NICE[@]}" tar --numeric-owner --xattrs -C "$root" \
        --exclude=./dev/* --exclude=./proc/* --exclude=./sys/* -cf "$BASE_TAR.tmp" .
    mv "$BASE_TAR.tmp" "$BASE_TAR"
    rm -rf "$root"
}

import_base() {
    local ctr
    "${BUILDAH[@]}" rmi -f "$BASE_IMAGE" >/dev/null 2>&1 || true
    ctr=$("${BUILDAH[@]}" from scratch)
    "${NICE[@]}" "${BUILDAH[@]}" add "$ctr" "$BASE_TAR" / >/dev/null
    "${BUILDAH[@]}" config --cmd bash \
        --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        --label org.opencontainers.image.description="Debian bookworm minbase (debootstrap)" \
        "$ctr"
    "${BUILDAH[@]}" commit --rm --quiet "$ctr" "$BASE_IMAGE" >/dev/null
}

if [[ -n ${ISPA_REFRESH_BASE:-} ]]; then rm -f "$BASE_TAR"; fi
say "base: $BASE_TAR"
if [[ ! -s $BASE_TAR ]]; then
    timed "debootstrap minbase bookworm" make_base_tarball
    "${BUILDAH[@]}" rmi -f "$BASE_IMAGE" >/dev/null 2>&1 || true
else
    TIMES+=("$(printf '%-34s %8s' "debootstrap minbase bookworm" cached)")
fi
if ! "${BUILDAH[@]}" inspect --type image "$BASE_IMAGE" >/dev/null 2>&1; then
    timed "import base image" import_base
else
    TIMES+=("$(printf '%-34s %8s' "import base image" cached)")
fi
du -h "$BASE_TAR" | cut -f1 | sed 's/^/base tarball: /'

# --- 3. the image ----------------------------------------------------------------------
if [[ -z ${ISPA_SKIP_BUILD:-} ]]; then
    say "build: $IMAGE"
    build_args=(build --isolation chroot --format docker --layers --pull=never
                --build-arg "BASE=$BASE_IMAGE" -f "$REPO/docker/Dockerfile" -t "$IMAGE")
    [[ -n ${ISPA_NO_CACHE:-} ]] && build_args+=(--no-cache)
    # A TLS-intercepting egress needs its CA for pip; a build secret never lands in a layer.
    ca=${ISPA_BUILD_CA:-/etc/ssl/certs/ca-certificates.crt}
    [[ -s $ca ]] && build_args+=(--secret "id=ca,src=$ca")
    build_image() {
        "${NICE[@]}" "${BUILDAH[@]}" "${build_args[@]}" "$REPO" 2>&1 | tee "$WORK/build.log" \
            | grep --line-buffered -E '(^|] )(STEP|COMMIT)|^(Error|error)' || true
        return "${PIPESTATUS[0]}"
    }
    timed "buildah build (docker/Dockerfile)" build_image \
        || die "image build failed (log: $WORK/build.log)"
    # vfs stores every layer as a full copy (~1.2 GB each here): keep this build's layer
    # cache, drop what failed or superseded builds left (working containers, untagged
    # images this build did not use), or the store grows by ~10 GB per changed build.
    gc_store() {
        local keep id name
        keep=$(grep -oE '^--> (Using cache )?[0-9a-f]{11,64}' "$WORK/build.log" \
               | awk '{print substr($NF, 1, 11)}' | sort -u)
        "${BUILDAH[@]}" rm --all >/dev/null 2>&1 || true
        "${BUILDAH[@]}" images --all --format '{{.ID}} {{.Name}}' | while read -r id name; do
            [[ $name == "<none>" ]] || continue
            grep -qx "${id:0:11}" <<<"$keep" || "${BUILDAH[@]}" rmi -f "$id" >/dev/null 2>&1 || true
        done
    }
    timed "prune superseded layers" gc_store
fi
"${BUILDAH[@]}" inspect --type image "$IMAGE" >/dev/null || die "no image $IMAGE"
IMAGE_SIZE=$("${BUILDAH[@]}" images --format '{{.Size}}' "$IMAGE" | head -1)
HEALTHCMD=$("${BUILDAH[@]}" inspect --type image "$IMAGE" | "$PY" -c '
import json, sys
test = json.load(sys.stdin)["Docker"]["config"]["Healthcheck"]["Test"]
assert test[0] == "CMD-SHELL", test
print(test[1])')
say "image $IMAGE: $IMAGE_SIZE; HEALTHCHECK: $HEALTHCMD"

# --- 4. run it ---------------------------------------------------------------------------
free_port() { "$PY" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
PORT=$(free_port)
MPORT=$(free_port)
CTR=ispa-smoke-$$
RUN_PID=
SPID=
cleanup() {  # the server first (it drains), then buildah; SIGKILL on buildah would orphan it
    local _
    if [[ -n $RUN_PID ]] && kill -0 "$RUN_PID" 2>/dev/null; then
        [[ -n $SPID ]] && kill -TERM "$SPID" 2>/dev/null
        for _ in $(seq 50); do kill -0 "$RUN_PID" 2>/dev/null || break; sleep 0.2; done
        kill -TERM "$RUN_PID" 2>/dev/null || true
        wait "$RUN_PID" 2>/dev/null || true
    fi
    "${BUILDAH[@]}" rm "$CTR" >/dev/null 2>&1 || true
}
trap cleanup EXIT

"${BUILDAH[@]}" from --pull=never --name "$CTR" "$IMAGE" >/dev/null
ENVS=(-e ISPA_HOST=127.0.0.1 -e "ISPA_PORT=$PORT" -e ISPA_METRICS_HOST=127.0.0.1
      -e "ISPA_METRICS_PORT=$MPORT" -e ISPA_MAX_SESSIONS=8 -e ISPA_GRACE_PERIOD_S=5)
say "run: ispa-server in $CTR on 127.0.0.1:$PORT (metrics :$MPORT)"
T_START=$(now)
"${BUILDAH[@]}" run --isolation chroot "${ENVS[@]}" "$CTR" -- ispa-server >"$WORK/server.log" 2>&1 &
RUN_PID=$!

# The server's host pid: chroot isolation keeps the host's pid namespace, and the process
# tree is buildah -> buildah-chroot-runtime -> buildah-chroot-exec -> ispa-server. Signals
# go to the server itself: buildah answers SIGTERM by killing its child outright.
server_pid() {
    local todo=("$RUN_PID") p kids
    while ((${#todo[@]})); do
        p=${todo[0]}
        todo=("${todo[@]:1}")
        if [[ $(cat "/proc/$p/comm" 2>/dev/null) == ispa-server ]]; then
            echo "$p"
            return
        fi
        kids=$(pgrep -P "$p" 2>/dev/null || true)
        [[ -n $kids ]] && todo+=($kids)
    done
}
health() { "$PY" -m ispa_client.cli --server "127.0.0.1:$PORT" --timeout 2 health >/dev/null 2>&1; }
ready=
for _ in $(seq 600); do
    if health; then ready=1; break; fi
    kill -0 "$RUN_PID" 2>/dev/null || break
    sleep 0.3
done
T_READY=$(since "$T_START")
[[ -n $ready ]] || { tail -30 "$WORK/server.log"; die "the server in the image never became SERVING"; }
TIMES+=("$(printf '%-34s %8s s' "container start to SERVING" "$T_READY")")
SPID=$(server_pid)
grep -h '"msg": "ready"' "$WORK/server.log" | head -1

# --- 5. checks -------------------------------------------------------------------------
say "check: the image's HEALTHCHECK, run inside the image"
timed "HEALTHCHECK inside the image" \
    "${BUILDAH[@]}" run --isolation chroot -e "ISPA_PORT=$PORT" "$CTR" -- sh -c "$HEALTHCMD" \
    || die "HEALTHCHECK failed inside the image"
echo "HEALTHCHECK: exit 0 (SERVING)"
"${BUILDAH[@]}" run --isolation chroot "$CTR" -- sh -c \
    '! python3 -c "import torch" 2>/dev/null && id -u && /opt/ispa/bin/python -c "import onnxruntime as o; print(\"onnxruntime\", o.__version__)"'

say "check: health + one Align + /metrics over loopback with the host's client SDK"
timed "health + Align from the host" "$PY" - "$PORT" "$MPORT" "${SPID:-0}" <<'EOF'
import sys
import time
import urllib.request

from ispa_client import PoseClient, ServingStatus
from ispa_pose.geometry import Viewpoint
from ispa_pose.rendering import TemplateRenderer
from ispa_pose.templates import TemplateRegistry

port, mport, pid = sys.argv[1], sys.argv[2], int(sys.argv[3])


def rss_mib() -> float:
    if not pid:
        return float("nan")
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


registry = TemplateRegistry.load("templates")
with TemplateRenderer(registry.for_category("chair"), 128, background=(128, 128, 128)) as r:
    photo = r.render(Viewpoint(30.0, 10.0, 0.0)).rgb
print(f"server RSS after warm-up: {rss_mib():.0f} MiB")
with PoseClient(f"127.0.0.1:{port}", timeout=60) as client:
    assert client.health() is ServingStatus.SERVING
    assert client.health("ispa.pose.v1.PoseService") is ServingStatus.SERVING
    t0 = time.perf_counter()
    with client.session("chair", image_size=128, max_iterations=2) as s:
        t1 = time.perf_counter()
        result = s.align(photo)
        t2 = time.perf_counter()
print(
    f"Align: viewpoint {result.viewpoint.azimuth:.1f}/{result.viewpoint.elevation:.1f}/"
    f"{result.viewpoint.tilt:.1f} deg, {result.iterations} iterations, "
    f"server {result.timings.total_ms:.0f} ms; CreateSession {1000 * (t1 - t0):.0f} ms, "
    f"Align round trip {1000 * (t2 - t1):.0f} ms"
)
print(f"server RSS after one session: {rss_mib():.0f} MiB")
text = urllib.request.urlopen(f"http://127.0.0.1:{mport}/metrics", timeout=10).read().decode()
line = next(
    ln for ln in text.splitlines()
    if ln.startswith("ispa_requests_total{") and 'grpc_method="Align"' in ln and '"OK"' in ln
)
assert float(line.rsplit(" ", 1)[1]) == 1.0, line
print("metrics:", line)
EOF

say "check: SIGTERM drains and exits 0"
t0=$(now)
[[ -n ${SPID:-} ]] || die "cannot find the server's pid under buildah run ($RUN_PID)"
echo "server pid $SPID: $(tr '\0' ' ' <"/proc/$SPID/cmdline")"
kill -TERM "$SPID"
# The server can miss a SIGTERM that the kernel hands to one of its worker threads: its
# main thread sleeps in an untimed Event.wait() and never runs the Python handler
# (reproduced with tgkill; the fix belongs in ispa_server/main.py). Say so, resend once.
for _ in $(seq 50); do grep -q '"signal received"' "$WORK/server.log" && break; sleep 0.1; done
if ! grep -q '"signal received"' "$WORK/server.log"; then
    echo "WARNING: ispa-server ignored SIGTERM for 5 s (delivered to a non-main thread?); sending it again" >&2
    TIMES+=("WARNING: first SIGTERM was ignored by the server and had to be resent")
    kill -TERM "$SPID"
fi
rc=0
wait "$RUN_PID" || rc=$?
RUN_PID=
TIMES+=("$(printf '%-34s %8s s' "SIGTERM to exit" "$(since "$t0")")")
[[ $rc = 0 ]] || { tail -20 "$WORK/server.log"; die "server exited $rc after SIGTERM"; }
grep -c '"msg": "stopped"' "$WORK/server.log" >/dev/null || die "no 'stopped' log line"
echo "exit status 0, log says stopped"

say "timings (image $IMAGE, $IMAGE_SIZE)"
printf '%s\n' "${TIMES[@]}"
echo "build_and_test: OK"
