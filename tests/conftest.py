"""Shared test settings and fixtures: a hypothesis profile sized for 2 CPU cores and no per-example deadline (JAX
compiles on first call), the `tiny` config and one set of finite `tiny` model parameters for every test module
of a worker (`param_fill.fill_params`: no initialiser is compiled)."""
import os

import jax
import pytest
from hypothesis import HealthCheck, settings

from experiments.configs import Config, get_config
from p3nav_jax import model
from param_fill import fill_params

settings.register_profile(
    "ci", max_examples=int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "25")), deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture], derandomize=True,
)
settings.load_profile("ci")


@pytest.fixture(scope="session")
def tiny() -> Config:
    """The `tiny` preset (CPU-sized; tests derive variants with experiments.configs.apply_overrides)."""
    return get_config("tiny")


@pytest.fixture(scope="session")
def tiny_params(tiny):
    """Finite parameters of the whole `tiny` model (one random draw, see param_fill), shared by the session."""
    return fill_params(model.param_shapes(tiny.model), jax.random.key(11))
