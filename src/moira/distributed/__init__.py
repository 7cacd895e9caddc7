"""MoIRA on Ray Serve: routed, multiplexed experts across replicas and machines (``moira[ray]``).

* ``moira.distributed.settings`` — the application's options (``RaySettings``), Ray-free;
* ``moira.distributed.ray_app`` — the deployments (``MoiraIngress``, ``ExpertReplica``) and the
  application builder ``build`` a Ray Serve config file names;
* ``moira.distributed.ray_backend`` — the ingress's expert backend (multiplexed handle calls);
* ``moira.distributed.launch`` — ``moira serve --ray``: start or join a cluster, run, shut down.

This package's ``__init__`` imports nothing (Ray is optional).
"""
