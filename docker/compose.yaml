# One ispa replica plus Prometheus scraping it.
#
#   docker compose -f docker/compose.yaml up --build     # gRPC :50051, Prometheus :9090
#   ispa --server localhost:50051 health
#
# Configuration is by ISPA_* variables (docs/deployment.md lists them). For more than
# one replica use the Kubernetes manifests in docker/k8s/ (a session-aware balancer).
name: ispa

services:
  ispa:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ispa:0.1.0
    ports:
      - "50051:50051"   # gRPC (ispa.pose.v1.PoseService, grpc.health.v1, reflection)
      - "9464:9464"     # Prometheus /metrics
    environment:
      ISPA_MAX_SESSIONS: "32"
      ISPA_SESSION_TTL_S: "600"
      ISPA_GRACE_PERIOD_S: "10"
      # Render worker processes: unset = one per core (at most 4), so sessions render
      # in parallel on a multi-core host; each adds ~150 MiB. 0 renders in-process.
      # ISPA_RENDER_PROCESSES: "2"
      ISPA_LOG_LEVEL: INFO
      # ISPA_TOKEN: change-me          # require "authorization: Bearer <token>"
    # SIGTERM drains; in-flight calls get ISPA_GRACE_PERIOD_S, so wait longer than that.
    stop_grace_period: 20s
    read_only: true
    tmpfs:
      - /tmp
    security_opt:
      - no-new-privileges:true
    cap_drop: [ALL]
    # Measured (tools/measure_resources.py): ~320 MiB serving, +~12 MiB per session,
    # +~150 MiB per render worker process.
    mem_limit: 1536m
    restart: unless-stopped
    # The image's HEALTHCHECK (ispa health over the gRPC health service) applies.

  prometheus:
    image: docker.io/prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    depends_on:
      ispa:
        condition: service_healthy
    restart: unless-stopped
