# syntax=docker/dockerfile:1
# ispa-server: one replica of ispa.pose.v1.PoseService.
#
#   docker build -f docker/Dockerfile -t ispa .          # from the repository root
#   docker run --rm -p 50051:50051 -p 9464:9464 ispa     # gRPC :50051, /metrics :9464
#   docker run --rm -e ISPA_MAX_SESSIONS=64 -e ISPA_TOKEN=s3cret ispa
#
# Debian bookworm, Debian's Python 3.11, the `server` extra only (onnxruntime, pyrender;
# never torch), Mesa's EGL and OSMesa for offscreen rendering on the CPU, the shipped
# networks (models/) and templates (templates/), a non-root user, configuration by
# ISPA_* environment variables (docs/deployment.md lists the useful ones).
#
# BASE: any Debian bookworm root filesystem. docker/build_and_test.sh debootstraps one
# from Debian's own packages and passes it here, so the image can be built without a
# registry.
#
# Build secret "ca" (optional): a CA bundle that pip should trust while building, for
# networks whose egress re-signs TLS. It is mounted for the pip steps only and never
# lands in a layer:  docker build --secret id=ca,src=/etc/ssl/certs/ca-certificates.crt
ARG BASE=docker.io/library/debian:bookworm-slim

# Layer order matters twice: dependencies change rarely and code often, and on a
# copy-per-layer store (buildah's vfs) every layer after a big one costs a full copy, so
# metadata goes first and the code, which changes most, comes last and small.

# --- venv: Debian's Python, an empty virtual environment, the project's metadata -------
# (shared by the two stages below)
FROM ${BASE} AS venv
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/ispa
COPY pyproject.toml README.md ./
COPY client/pyproject.toml client/README.md ./client/

# --- deps: the venv with the pinned dependencies of the server extra -----------------
# The client's, the pose library's and the server's pins and the build backend, read from
# the two pyproject.toml files (ispa[...] self-references dropped): code changes do not
# re-download ~250 MB of wheels, and the code layer below builds offline
# (--no-build-isolation).
FROM venv AS deps
RUN --mount=type=cache,target=/root/.cache/pip \
    --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    python3 -c 'import tomllib; d = tomllib.load(open("pyproject.toml", "rb")); p = d["project"]; \
c = tomllib.load(open("client/pyproject.toml", "rb"))["project"]; x = p["optional-dependencies"]; \
reqs = d["build-system"]["requires"] + c["dependencies"] + x["pose"] + x["server"]; \
print("\n".join(r for r in reqs if not r.startswith(("ispa[", "ispa-client"))))' \
      > /tmp/requirements.txt \
 && /opt/ispa/bin/pip install -r /tmp/requirements.txt
# Keeps that RUN from being the stage's last instruction: as the last one it was rebuilt
# on every build here (buildah 1.28, with build_and_test.sh's layer pruning), and it
# installs ~900 MB; with this line after it, it comes from the layer cache.
LABEL org.opencontainers.image.title="ispa dependencies"

# --- build: the ispa packages alone, in an otherwise empty venv at the same path ------
# (so the console scripts' shebang is /opt/ispa/bin/python3); small, so a code change
# rebuilds small layers. train/ (training, torch) and lab/ (evaluation, benchmarks,
# matplotlib) are not in the build context: only ispa_client (client/), ispa_pose and
# ispa_server are installed, without dependencies (deps has them; no matplotlib).
FROM venv AS build
RUN --mount=type=cache,target=/root/.cache/pip \
    --mount=type=secret,id=ca \
    if [ -s /run/secrets/ca ]; then export PIP_CERT=/run/secrets/ca; fi; \
    python3 -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"]))' \
      > /tmp/build-requirements.txt \
 && /opt/ispa/bin/pip install -r /tmp/build-requirements.txt
COPY client ./client
COPY pose ./pose
COPY server ./server
RUN /opt/ispa/bin/pip install --no-deps --no-build-isolation --no-index ./client '.[server]' \
 && site=$(/opt/ispa/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])') \
 && mkdir /stage \
 && tar -cf - "$site"/ispa "$site"/ispa_client "$site"/ispa_pose "$site"/ispa_server "$site"/ispa-*.dist-info "$site"/ispa_client-*.dist-info \
      /opt/ispa/bin/ispa /opt/ispa/bin/ispa-server | tar -xf - -C /stage

# --- runtime -----------------------------------------------------------------------
FROM ${BASE} AS runtime
# Mesa's shader cache goes to $XDG_CACHE_HOME: /tmp, so a read-only root filesystem
# with an emptyDir (or tmpfs) on /tmp works. PYGLET_HEADLESS: pyrender imports pyglet,
# which otherwise loads X11 libraries the image does not have ("'NoneType' object has
# no attribute 'XRenderFindVisualFormat'" on EGL and OSMesa alike). PYOPENGL_PLATFORM
# is left unset: the server probes EGL, then OSMesa; set egl or osmesa to skip the probe.
# MALLOC_ARENA_MAX=2: sessions are created on many RPC threads and glibc keeps what a
# closed session frees in per-thread arenas (measured: a second cycle of 60 sessions
# grew RSS by 195 MB without it, 31 MB with it; docs/performance.md).
ENV PATH=/opt/ispa/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    PYTHONUNBUFFERED=1 \
    PYGLET_HEADLESS=true \
    MALLOC_ARENA_MAX=2 \
    XDG_CACHE_HOME=/tmp/.cache \
    ISPA_MODELS_DIR=/opt/ispa-data/models \
    ISPA_TEMPLATES_DIR=/opt/ispa-data/templates \
    ISPA_PORT=50051 \
    ISPA_METRICS_PORT=9464
WORKDIR /tmp
EXPOSE 50051 9464
# The standard gRPC health service through the client CLI (exit 0 only when SERVING).
# start-period covers model loading and the first renderer warm-up (~5-10 s on 1 CPU).
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ispa --server "127.0.0.1:${ISPA_PORT:-50051}" --timeout 3 health >/dev/null || exit 1
# SIGTERM drains: health NOT_SERVING, new calls UNAVAILABLE, in-flight calls get
# ISPA_GRACE_PERIOD_S (10 s) to finish; give the runtime more than that before SIGKILL
# (docker stop -t 20; Kubernetes: terminationGracePeriodSeconds).
STOPSIGNAL SIGTERM
ENTRYPOINT ["ispa-server"]

# python3 must be the Debian Python the venv was made with (same BASE: it is).
# libegl1 libegl-mesa0 libgl1-mesa-dri: EGL on llvmpipe; libosmesa6: the fallback.
# libopengl0 libgl1: the GL entry points PyOpenGL loads by name ("OpenGL", then "GL")
# on both platforms; without them EGL fails with "'NoneType' object has no attribute
# 'glGetError'" and OSMesa with 'Library "GL" not found'.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      python3 libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libopengl0 libgl1 \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb /var/log/apt /var/log/dpkg.log \
 && groupadd --system --gid 10001 ispa \
 && useradd --system --uid 10001 --gid ispa --home-dir /nonexistent --no-create-home \
      --shell /usr/sbin/nologin ispa
# COPY writes root-owned files whatever USER says: the code and data stay read-only.
USER 10001:10001
COPY --from=deps /opt/ispa /opt/ispa
COPY templates /opt/ispa-data/templates
COPY models /opt/ispa-data/models
COPY --from=build /stage/ /
# (docker/build_and_test.sh checks that it imports, that torch is absent, and serves.)
