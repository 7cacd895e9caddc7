"""``python -m moira.testing.tiny_server``: ``moira serve`` over the test doubles, in its own process.

The tiny pool routed by the hashing encoder, its experts genuine PEFT adapters on a tiny MLP
(``moira.testing.serving.tiny_regime_backend``): a real server process (uvicorn, the scheduler,
every limit) that starts in a second and needs no model, for tests that measure the process from
outside (its memory under 10,000 prompts). It prints the banner ``moira serve`` prints, so
``moira.server.process.ServerProcess`` can start it.

Usage::

    python -m moira.testing.tiny_server --port 0 --max-prompt-chars 4096 --cache-mb 2
"""

from __future__ import annotations

import argparse
import tempfile


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--max-prompt-chars", type=int, default=4096)
    p.add_argument("--cache-mb", type=float, default=64.0)
    p.add_argument("--route-cache", type=int, default=4096)
    args = p.parse_args(argv)

    from moira.engine import Engine
    from moira.routers import make_router
    from moira.server.app import ServerConfig, bind, build_app, serve
    from moira.testing import hashing_encoder, tiny_pool
    from moira.testing.serving import tiny_regime_backend

    cache = int(args.cache_mb * 1024 * 1024)
    sock = bind(args.host, args.port)
    pool = tiny_pool()
    with tempfile.TemporaryDirectory() as tmp:
        backend = tiny_regime_backend(tmp, pool, text_cache_bytes=cache)
        router = make_router("embedding", pool, encoder=hashing_encoder(256), descriptions="examples", cache=False)
        engine = Engine(router, backend, route_cache=args.route_cache, route_cache_bytes=cache, records_bytes=cache)
        app = build_app(engine, ServerConfig(max_prompt_chars=args.max_prompt_chars))
        host, port = sock.getsockname()[:2]
        print(f"moira serve: listening on ws://{host}:{port} (test doubles)", flush=True)
        print(f"moira serve: pool {pool.name!r}, tiny MLP adapters, hashing-encoder router", flush=True)
        serve(app, sock)


if __name__ == "__main__":
    main()
