"""MoIRA's policy server: the episode engine behind a websocket (openpi's protocol) and an HTTP API.

* ``moira.wire`` (below the server, the client and remote experts) — msgpack-numpy frames,
  byte-compatible with openpi-client (numpy + msgpack only);
* ``moira.server.scheduler`` — continuous batching: a worker per backend lane, one for routing, one for the rest;
* ``moira.server.metrics`` — Prometheus counters and histograms;
* ``moira.server.state`` — the configuration, the state both transports share, checks and error mapping;
* ``moira.server.models`` — the HTTP bodies (pydantic; the OpenAPI schema);
* ``moira.server.websocket`` — openpi's protocol on one connection;
* ``moira.server.app`` — the FastAPI application (``build_app``: HTTP routes, the websocket at ``/``) and ``serve``.

This package's ``__init__`` imports nothing.
"""
