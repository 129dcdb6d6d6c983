"""Shared test settings and fixtures: a hypothesis profile sized for 2 CPU cores and no per-example deadline (JAX
compiles on first call), the `tiny` config and one set of finite `tiny` model parameters for every test module
of a worker (`param_fill.fill_params`: no initialiser is compiled), and the files' order: dearest first."""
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


# The files that compile whole programs, dearest first (worker-seconds on 2 idle cores, empty compile cache,
# experiments/results/2026-12-22_cpu_suite/NOTES.md). `make test` hands whole files to its 2 workers in
# collection order (`--dist loadfile --no-loadscope-reorder`); xdist's default order, by number of tests, put
# the one-test over-fitting file (~200 s) last, where one worker could be left running it after the other had run
# out of files. Dearest first is the longest-processing-time rule: the many cheap files fill in behind.
DEAREST_FIRST = ("test_train.py", "test_finetune_refill.py", "test_planner_overfit.py", "test_pretrain_layout.py",
                 "test_env.py", "test_evaluate.py", "test_learning.py", "test_model.py", "test_layers.py",
                 "test_perception.py", "test_planner.py", "test_render.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(DEAREST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))       # stable: each file keeps its order
