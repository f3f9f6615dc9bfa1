import jax

jax.config.update("jax_enable_x64", True)

from studies._cli import enable_compile_cache, run_cli  # noqa: E402

# the studies' persistent XLA cache (EXJAX_CACHE): a program one test file, worker or the quick
# selection compiled (a model build's jitted bounds, a batch) is read back, not compiled again
enable_compile_cache()

import dataclasses  # noqa: E402
import pathlib  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

from exjax import simulate as sim  # noqa: E402
from exjax.config import Config  # noqa: E402
from exjax.params import default_arm  # noqa: E402


@pytest.fixture(scope="session")
def arm():
    return default_arm()


@pytest.fixture(scope="session")
def cfg():
    # "bucket" mode skips the combined-mode bisection; everything else is the paper's.
    return Config(mode="bucket")


@pytest.fixture(scope="session")
def model(cfg):
    return sim.build_model(cfg)


@pytest.fixture(scope="session")
def batched_rollout():
    """One jitted, vmapped rollout shared by every test (compiles once per spec)."""
    return jax.jit(jax.vmap(sim.rollout, (None, 0, None)), static_argnums=2)


def make_batch(model, n, seed=0, kc_range=None, spec=None):
    """n samples with random k_c / rho profiles inside the ranges, random noise
    (single-rate noise layout unless ``spec`` says otherwise), the nominal contact length."""
    k = model.knots_x.shape[0]
    keys = jax.random.split(jax.random.key(seed), 4)
    lo, hi = model.soil.kc_range if kc_range is None else jnp.asarray(kc_range)
    kc = jax.random.uniform(keys[0], (n, k), minval=lo, maxval=hi)
    rlo, rhi = model.soil.rho_range
    rho = jax.random.uniform(keys[1], (n, k), minval=rlo, maxval=rhi)
    x0 = jax.random.uniform(keys[3], (n, 3, 2), minval=-1, maxval=1) * jnp.deg2rad(0.4)
    spec = spec or sim.LoopSpec()
    noise = jax.vmap(lambda k: sim.noise_from_key(model, spec, k))(jax.random.split(keys[2], n))
    return sim.Sample(kc=kc, rho=rho, noise=noise, x0=x0, mass_scale=jnp.ones((n, 3)),
                      contact_length=jnp.full(n, model.soil.contact_length))


@pytest.fixture(scope="session")
def spec(cfg):
    return sim.spec_of(cfg)


def with_replace(obj, **kw):
    return dataclasses.replace(obj, **kw)


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs():
    """Drop every module's compiled XLA programs when it is done: the suite's peak memory is
    then one module's programs, not all of them (docs/findings.md: under 2 GiB)."""
    yield
    import gc

    jax.clear_caches()
    gc.collect()


LITERAL = pathlib.Path(__file__).parents[1] / "configs" / "literal.toml"


def run_worst_case(args):
    """studies.worst_case's main on args, as its command line runs it; without the integration
    check (a compile of its own) unless args ask for it (the ``four`` fixture does)."""
    from studies import worst_case

    args = [str(a) for a in args]
    return run_cli(worst_case.main, args if "--integration-check" in args else args + ["--integration-check", "0"])
