# The ispa replicas: Deployment, headless Service (for the session-aware balancer in
# nginx.yaml), HorizontalPodAutoscaler, PodDisruptionBudget.
#
# Sizing, measured with tools/measure_resources.py on the host venv (same code and
# pins as the image; 2 shared x86-64 cores busy with other work, so read the CPU figures
# as upper bounds and rerun it on your nodes):
#   RSS when SERVING (models loaded, one renderer warmed)     ~310 MiB
#   + per session (a warmed 192 px renderer)                  ~12.7 MiB
#   RSS with 1 / 8 / 16 / 32 sessions                         334 / 429 / 532 / 731 MiB
#   peak after 4 concurrent Aligns of 1024x1024 photos        802 MiB (32 sessions held)
#   CPU per CreateSession (renderer build + warm-up)          0.15 CPU-s
#   CPU per Align, default options (5 iterations, 256 px photo):
#     ISPA_INFERENCE_THREADS=1                                0.22 CPU-s (0.31 s wall)
#     onnxruntime's default (one thread per core, here 2)     0.45 CPU-s (0.64 s wall)
#   CPU per Align, max_iterations=1 (threads=1)               0.05 CPU-s
#   start to SERVING                                          ~4 s (5-7 s in the image)
# So, with ISPA_MAX_SESSIONS=32: memory request 1 GiB (731 MiB of sessions + in-flight
# photos), limit 1.5 GiB (ISPA_MAX_IMAGE_PIXELS lets one photo decode to ~50 MB of RGB);
# CPU request 1: ~4.5 default Aligns/s per CPU, so the HPA's 70% target adds replicas
# above ~3 sustained Aligns/s per pod. No CPU limit: throttling the render-and-compare
# loop only adds latency. One onnxruntime thread per network: more threads than the pod
# has CPUs cost twice the CPU per Align above.
#
# Sessions and scaling: a session lives on the replica its id hashes to (nginx.yaml).
# Scaling out or in, or a replica restarting, moves the sessions of one ring segment;
# each moved session costs one renderer warm-up (0.15 CPU-s, ~0.2 s) on its first call
# to the new replica, not an error. The HPA's scale-down is slowed down for that reason.
#
# Termination: the preStop pause (10 s) keeps the pod serving normally while Kubernetes
# removes it from the headless Service and nginx re-resolves (DNS TTL 5 s + nginx
# valid=5s); then SIGTERM drains: health NOT_SERVING, new calls UNAVAILABLE, in-flight
# calls get ISPA_GRACE_PERIOD_S (10 s). terminationGracePeriodSeconds (30) > 10 + 10.
# ISPA_DRAIN_DELAY_S stays 0: once nginx no longer routes here there is nothing to wait
# for, and answering UNAVAILABLE longer would only burn the clients' retries.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ispa
  labels: {app.kubernetes.io/name: ispa, app.kubernetes.io/part-of: ispa}
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    # One replica at a time: each replacement moves ~1/N of the sessions.
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  selector:
    matchLabels: {app.kubernetes.io/name: ispa}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ispa, app.kubernetes.io/part-of: ispa}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: ispa}
      containers:
        - name: ispa
          image: registry.example.com/ispa:0.1.0   # docker/Dockerfile
          imagePullPolicy: IfNotPresent
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9464, protocol: TCP}
          env:
            - {name: ISPA_MAX_SESSIONS, value: "32"}
            - {name: ISPA_SESSION_TTL_S, value: "600"}
            - {name: ISPA_MAX_WORKERS, value: "16"}
            # Behind nginx's session hash CreateSession lands on any replica: build the
            # session where its first call is routed instead (docs/server.md).
            - {name: ISPA_LAZY_SESSIONS, value: "true"}
            # onnxruntime threads per network: match the CPU request, not the node's
            # core count (its default); measured above: half the CPU per Align.
            - {name: ISPA_INFERENCE_THREADS, value: "1"}
            # Mesa llvmpipe: one rasterizer thread. Same latency on a 1-CPU replica at
            # half the CPU per Align (docs/performance.md, run 6).
            - {name: LP_NUM_THREADS, value: "1"}
            # Render in the server process: a 1-CPU replica gains nothing from render
            # worker processes (they let several cores render at once) and each would
            # add ~150 MiB. Scale with replicas instead.
            - {name: ISPA_RENDER_PROCESSES, value: "0"}
            - {name: ISPA_GRACE_PERIOD_S, value: "10"}
            - {name: ISPA_DRAIN_DELAY_S, value: "0"}
            - {name: ISPA_LOG_LEVEL, value: INFO}
            # Skip the EGL-then-OSMesa probe at start-up (llvmpipe EGL works in the image).
            - {name: PYOPENGL_PLATFORM, value: egl}
            # - name: ISPA_TOKEN
            #   valueFrom: {secretKeyRef: {name: ispa, key: token}}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 1536Mi}
          # Native gRPC probes (Kubernetes >= 1.27) on the standard health service, which
          # reports NOT_SERVING while models load and while draining.
          startupProbe:
            grpc: {port: 50051, service: ispa.pose.v1.PoseService}
            periodSeconds: 2
            failureThreshold: 60        # up to 2 minutes to load on a slow node
          readinessProbe:
            grpc: {port: 50051, service: ispa.pose.v1.PoseService}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc: {port: 50051, service: ispa.pose.v1.PoseService}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              exec: {command: ["sleep", "10"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            # Mesa's shader cache and Python's temporary files (XDG_CACHE_HOME=/tmp/.cache).
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
---
# Headless: DNS returns every ready pod (A and SRV records), which nginx re-resolves.
# Not for clients: they use ispa-lb (nginx.yaml), which keeps sessions on one replica.
apiVersion: v1
kind: Service
metadata:
  name: ispa-replicas
  labels: {app.kubernetes.io/name: ispa, app.kubernetes.io/part-of: ispa}
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector: {app.kubernetes.io/name: ispa}
  ports:
    # The port name makes the SRV record _grpc._tcp.ispa-replicas.<ns>.svc.
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
    - {name: metrics, port: 9464, targetPort: metrics, protocol: TCP}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: ispa
  labels: {app.kubernetes.io/name: ispa, app.kubernetes.io/part-of: ispa}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: ispa}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
    # Memory grows with held sessions (~13 MiB each), not with load: the session cap
    # and the TTL bound it, so it is no scaling signal; CPU is.
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - {type: Pods, value: 2, periodSeconds: 60}
    scaleDown:
      # Every removal moves that replica's sessions (one warm-up each): go slowly.
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 120}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ispa
  labels: {app.kubernetes.io/name: ispa, app.kubernetes.io/part-of: ispa}
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: ispa}
