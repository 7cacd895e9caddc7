"""schemathesis against the HTTP API's own OpenAPI schema: no generated request gets a 5xx, and every
answer matches the documented responses. Bounded: a few examples per operation, no deadline."""

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance

from moira.engine import Engine, PolicyBackend, check_state
from moira.routers import make_router
from moira.server.app import ServerConfig, build_app
from moira.testing import hashing_encoder, tiny_pool

STATE = "observation/state"


class _Policy:
    stateless = True

    def infer(self, obs):
        return {"actions": np.zeros((4, 2), np.float32) + np.asarray(obs[STATE], np.float32).sum()}

    def reset(self):
        pass


class _Backend(PolicyBackend):
    def check_observation(self, obs):
        check_state(obs, STATE, 3)


def _app():
    pool = tiny_pool()
    router = make_router("embedding", pool, encoder=hashing_encoder(256), descriptions="examples", cache=False)
    engine = Engine(router, _Backend({e: _Policy() for e in pool.ids}, horizon=4, action_dim=2))
    # A live episode with a short id, which generated path parameters sometimes hit.
    engine.start("open the top drawer", episode_id="0")
    return build_app(engine, ServerConfig(max_frame_bytes=64 * 1024))


schema = schemathesis.openapi.from_asgi("/openapi.json", _app())


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_its_schema(case):
    case.call_and_validate(checks=[not_a_server_error, status_code_conformance, response_schema_conformance])
