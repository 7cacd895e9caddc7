# MoIRA on Ray Serve. Run it with either
#   moira serve --ray --config deploy/ray/serve.yaml          (starts a local cluster, or joins one with --address)
#   serve run deploy/ray/serve.yaml                           (Ray's own CLI, on a running cluster: `serve deploy`)
# Robots connect to http_options' host and port exactly as to `moira serve` (openpi websocket at /, HTTP /v1).
# The application's args are `moira serve`'s options (moira.distributed.settings.RaySettings); options given
# on the `moira serve --ray` command line win over them.
proxy_location: HeadOnly
http_options:
  host: 127.0.0.1
  port: 8000

applications:
  - name: moira
    route_prefix: /
    import_path: moira.distributed.ray_app:build
    args:
      pool: metaworld                 # a built-in name, or a pool.yaml path that exists on every node
      regime: multi-lora              # or disk-swap
      max_models_per_replica: 3       # adapters one expert replica holds at once (least recently used out)
      expert_timeout_s: 10            # the ingress's deadline for one expert query (replica restarts included)
      max_prompt_chars: 4096
      route_cache: 4096
      cache_mb: 64
      # token: set it here, or pass --token / MOIRA_TOKEN to `moira serve --ray`
    deployments:
      - name: MoiraIngress            # routing and episode state; scale it for many robots
        num_replicas: 1
        max_ongoing_requests: 1024    # a websocket connection is one long request
        ray_actor_options: {num_cpus: 0.5}
      - name: ExpertReplica           # the backbone and a bounded set of adapters per replica
        num_replicas: 2               # or: autoscaling_config: {min_replicas: 1, max_replicas: 8, target_ongoing_requests: 16}
        max_ongoing_requests: 256
        ray_actor_options: {num_cpus: 0.5}
