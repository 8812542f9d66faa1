# The session-aware gRPC load balancer in front of the ispa replicas.
#
# Every call of a session carries its id in the x-ispa-session header (the SDK sets it);
# nginx hashes it onto a consistent-hash ring of the replicas, so a session's calls land
# on the replica that holds its warmed renderer, and adding or removing a replica moves
# only the sessions of the ring segment that changed (about 1/N of them), each at the
# cost of one renderer warm-up on its new replica (ids are self-describing; no error).
#
# Replicas come and go with their pod IPs: nginx re-resolves them from the headless
# Service's DNS SRV records (`resolve` + `service=grpc`, nginx >= 1.27.3; the official
# nginx image). SRV matters: with a plain `server <headless name> resolve;` every pod
# would get the same ring position (the ring hashes the server *name*), and nginx would
# round-robin among them, i.e. no stickiness at all. With SRV each pod is its own
# name (10-1-2-3.ispa-replicas.<ns>.svc...), hence its own ring points.
#
# Several nginx pods agree on the ring as long as they see the same DNS answer, so the
# ispa-lb Service may spread clients over them freely (it balances connections, not
# calls; a client's HTTP/2 connection stays on one nginx pod, which is fine).
#
# Tested locally (tests/integration/test_scaleout.py) with Debian's nginx 1.22 and
# static `server` lines; `resolve`/`service=` need 1.27.3+, which Debian 12 lacks.
apiVersion: v1
kind: ConfigMap
metadata:
  name: ispa-lb
  labels: {app.kubernetes.io/name: ispa-lb, app.kubernetes.io/part-of: ispa}
data:
  nginx.conf: |
    worker_processes auto;
    pid /tmp/nginx.pid;
    error_log /dev/stderr notice;
    events { worker_connections 4096; }

    http {
        client_body_temp_path /tmp/client_body;
        proxy_temp_path /tmp/proxy;
        fastcgi_temp_path /tmp/fastcgi;
        uwsgi_temp_path /tmp/uwsgi;
        scgi_temp_path /tmp/scgi;

        log_format grpc escape=json '{"time":"$time_iso8601","uri":"$uri",'
            '"session":"$http_x_ispa_session","upstream":"$upstream_addr",'
            '"status":"$status","grpc_status":"$sent_trailer_grpc_status",'
            '"request_time":"$request_time","request_id":"$request_id"}';
        access_log /dev/stdout grpc;

        # Pod IPs change: re-resolve every 5 s (CoreDNS answers with a 5 s TTL too).
        resolver kube-dns.kube-system.svc.cluster.local valid=5s ipv6=off;
        resolver_timeout 2s;

        # Calls without a session (CreateSession, ListTemplates, health) hash on the
        # request id: they spread over the replicas instead of piling onto one.
        map $http_x_ispa_session $ispa_route {
            ""      $request_id;
            default $http_x_ispa_session;
        }

        upstream ispa {
            zone ispa 512k;
            hash $ispa_route consistent;
            # SRV records of the headless Service's port named "grpc" (see above).
            server ispa-replicas.ispa.svc.cluster.local service=grpc resolve
                   max_fails=1 fail_timeout=10s;
            keepalive 64;
        }

        server {
            listen 8080;
            http2 on;
            # The server accepts messages up to ISPA_MAX_MESSAGE_BYTES (64 MiB).
            client_max_body_size 64m;
            location / {
                grpc_pass grpc://ispa;
                # A refused or reset connection (a replica gone) moves the call to the
                # next replica on the ring before anything reached the client. An
                # UNAVAILABLE *answer* (a draining replica) is a normal HTTP 200 to nginx
                # and goes back to the client, whose SDK retries it.
                grpc_next_upstream error timeout;
                grpc_next_upstream_tries 3;
                grpc_connect_timeout 2s;
                # Long enough for AlignStream with many iterations.
                grpc_read_timeout 300s;
                grpc_send_timeout 300s;
                grpc_set_header x-request-id $request_id;
            }
        }

        server {
            listen 8081;
            access_log off;
            location = /healthz { return 200 "ok\n"; }
            location = /stub_status { stub_status; }
        }
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ispa-lb
  labels: {app.kubernetes.io/name: ispa-lb, app.kubernetes.io/part-of: ispa}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: ispa-lb}
  template:
    metadata:
      labels: {app.kubernetes.io/name: ispa-lb, app.kubernetes.io/part-of: ispa}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 101          # the official image's nginx user
        runAsGroup: 101
        seccompProfile: {type: RuntimeDefault}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: ispa-lb}
      containers:
        - name: nginx
          # >= 1.27.3 for `resolve` and `service=` in upstream blocks.
          image: docker.io/library/nginx:1.28
          args: ["nginx", "-c", "/etc/nginx/ispa/nginx.conf", "-g", "daemon off;"]
          ports:
            - {name: grpc, containerPort: 8080}
            - {name: status, containerPort: 8081}
          readinessProbe:
            httpGet: {path: /healthz, port: status}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: status}
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            # Let the ispa-lb endpoint removal reach kube-proxy before nginx stops
            # accepting; nginx then finishes in-flight calls on SIGQUIT.
            preStop:
              exec: {command: ["/bin/sh", "-c", "sleep 5 && nginx -s quit -c /etc/nginx/ispa/nginx.conf; sleep 10"]}
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: config, mountPath: /etc/nginx/ispa, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: ispa-lb}
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
---
# What clients connect to: ispa-lb.<namespace>.svc:50051 (plaintext gRPC; put TLS on an
# Ingress/Gateway in front, or set ISPA_TLS_CERT/KEY and grpc_pass grpcs://).
apiVersion: v1
kind: Service
metadata:
  name: ispa-lb
  labels: {app.kubernetes.io/name: ispa-lb, app.kubernetes.io/part-of: ispa}
spec:
  selector: {app.kubernetes.io/name: ispa-lb}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ispa-lb
  labels: {app.kubernetes.io/name: ispa-lb, app.kubernetes.io/part-of: ispa}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: ispa-lb}
