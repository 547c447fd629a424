# legible.ray on Kubernetes with KubeRay: a RayService runs the Serve
# application of deploy/ray/serve_config.yaml on a Ray cluster whose worker
# pods the Ray autoscaler adds and removes with the replicas.
#
# UNTESTED, on paper: there is no Kubernetes cluster (and no container
# engine) where this project is developed, so this manifest has never been
# applied, as deploy/kubernetes and deploy/kserve have not. What it needs
# that is not here: the KubeRay operator (ray.io/v1 CRDs) installed, and an
# image `legible-ray` holding Ray, the package and the models, e.g.
#
#   FROM rayproject/ray:2.40.0-py311
#   RUN pip install "legible[ray]"           # or a wheel built by maturin from python/
#   COPY models /models
#
# The Serve application and its HTTP routes are what python/tests_ray tests
# on a local two-node Ray cluster.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: legible
spec:
  serviceUnhealthySecondThreshold: 300
  deploymentUnhealthySecondThreshold: 300
  serveConfigV2: |
    applications:
      - name: legible
        route_prefix: /
        import_path: legible.ray:app
        args:
          policies: /models/cartpole-targets/set.toml
          max_batch_size: 16
          batch_wait_timeout_s: 0.0
        deployments:
          - name: legible
            ray_actor_options:
              num_cpus: 1
            max_ongoing_requests: 128
            autoscaling_config:
              min_replicas: 1
              max_replicas: 16
              target_ongoing_requests: 16
  rayClusterConfig:
    rayVersion: "2.40.0"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        # No replicas on the head: it runs GCS, the Serve controller and
        # the episode store.
        num-cpus: "0"
      template:
        spec:
          containers:
            - name: ray-head
              image: legible-ray:latest
              resources:
                requests: {cpu: "1", memory: 2Gi}
                limits: {cpu: "2", memory: 4Gi}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8000, name: serve}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: legible-ray:latest
                resources:
                  requests: {cpu: "2", memory: 2Gi}
                  limits: {cpu: "2", memory: 2Gi}
