# legible.ray for `serve deploy` (a running Ray cluster) or `serve run`:
#
#   serve deploy deploy/ray/serve_config.yaml      # onto the cluster at RAY_ADDRESS
#   serve run deploy/ray/serve_config.yaml         # a local Ray, in the foreground
#
# One application, legible.ray:app, on Serve's HTTP port: /v1/act and the
# KServe v2 routes answer as `legible serve` does. `args` are
# legible.ray.LegibleArgs; `deployments` are Serve's own per-deployment
# options and take precedence over the args' replica settings.
#
# `policies`: a set file (or model files) every node can read. A relative
# path is taken from the directory `serve` runs in when it exists there (and
# made absolute); on a multi-node cluster give a path that exists on every
# node (a shared volume, or an image with the models, as
# deploy/ray/rayservice.yaml does).
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: legible
    route_prefix: /
    import_path: legible.ray:app
    args:
      policies: models/cartpole-targets/set.toml
      # Concurrent requests to one replica become one engine call: at most
      # this many requests; 0 s: no waiting for company (what is queued
      # while the engine is busy runs next, as `legible serve` does).
      max_batch_size: 16
      batch_wait_timeout_s: 0.0
      max_request_rows: 64
      threads: 1
      # Server-side episodes (`episode` ids) live in one EpisodeStore actor
      # shared by the replicas; client-carried ones (`episode_state`) need
      # nothing on the server.
      max_episodes: 100000
      episode_ttl_s: 900
      episode_lease_s: 30
    deployments:
      - name: legible
        # A replica runs the engine on one thread: one CPU each.
        ray_actor_options:
          num_cpus: 1
        max_ongoing_requests: 128
        # Replicas follow the load: about 16 requests in flight per replica.
        autoscaling_config:
          min_replicas: 1
          initial_replicas: 2
          max_replicas: 8
          target_ongoing_requests: 16
          upscale_delay_s: 5
          downscale_delay_s: 60
        health_check_period_s: 5
        graceful_shutdown_timeout_s: 20
