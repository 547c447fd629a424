# legible serve as a KServe InferenceService with a custom predictor: the
# v2 protocol is what KServe routes to, and the probes use its health
# routes. KServe's autoscaler scales the replicas; see
# deploy/kubernetes/legible.yaml for how episodes behave across them.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: legible-cartpole
  annotations:
    serving.kserve.io/enable-prometheus-scraping: "true"
    prometheus.kserve.io/port: "8080"
    prometheus.kserve.io/path: /metrics
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 8
    containers:
      - name: kserve-container
        image: legible:latest
        env:
          - {name: LEGIBLE_POLICIES, value: /models/cartpole-targets/set.toml}
          - {name: LEGIBLE_ADDR, value: "0.0.0.0:8080"}
          - {name: PROTOCOL, value: v2}
        ports:
          # KServe allows one port per predictor container: HTTP. For gRPC,
          # run a second InferenceService with LEGIBLE_GRPC_ADDR and
          # `name: h2c` on port 8081 instead.
          - {name: http1, containerPort: 8080, protocol: TCP}
        livenessProbe:
          httpGet: {path: /v2/health/live, port: 8080}
        readinessProbe:
          httpGet: {path: /v2/health/ready, port: 8080}
        resources:
          requests: {cpu: "2", memory: 256Mi}
          limits: {memory: 1Gi}
