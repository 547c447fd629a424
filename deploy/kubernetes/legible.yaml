# legible serve as replicas behind a Service (plain Kubernetes).
#
# The server is stateless apart from server-side episodes, so replicas
# scale freely for requests without an episode and for client-carried
# episodes (`episode_state`). Server-side episodes (`episode: ID`) need
# every step of an episode on one replica: use client-carried state, or
# an ingress with affinity on the episode id (README, "Scaling out").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: legible
  labels: {app: legible}
spec:
  replicas: 3
  selector:
    matchLabels: {app: legible}
  template:
    metadata:
      labels: {app: legible}
      annotations:
        # Scraped by a Prometheus that honours the common annotations.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than --shutdown-timeout-s, so requests in flight finish.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: legible
          image: legible:latest          # built from the repository's Dockerfile
          args: ["--max-batch", "64"]
          env:
            - {name: LEGIBLE_POLICIES, value: /models/cartpole-targets/set.toml}
            - {name: LEGIBLE_ADDR, value: "0.0.0.0:8080"}
            - {name: LEGIBLE_GRPC_ADDR, value: "0.0.0.0:8081"}
            - {name: LEGIBLE_SHUTDOWN_TIMEOUT_S, value: "30"}
            # One engine thread; the rest of the CPU is HTTP.
            - {name: LEGIBLE_THREADS, value: "1"}
          ports:
            - {name: http, containerPort: 8080}
            - {name: grpc, containerPort: 8081}
          livenessProbe:
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 10
          readinessProbe:
            # 503 once SIGTERM arrives, so the Service stops routing here
            # while in-flight requests finish.
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 2
          resources:
            requests: {cpu: "2", memory: 256Mi}
            limits: {memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
---
apiVersion: v1
kind: Service
metadata:
  name: legible
  labels: {app: legible}
spec:
  selector: {app: legible}
  ports:
    - {name: http, port: 8080, targetPort: http}
    - {name: grpc, port: 8081, targetPort: grpc, appProtocol: kubernetes.io/h2c}
---
# With the Prometheus Operator: scrape every replica's /metrics.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: legible
spec:
  selector:
    matchLabels: {app: legible}
  endpoints:
    - {port: http, path: /metrics, interval: 15s}
