import jax
import pytest

# catch silent broadcasting bugs in the library's array code
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def key():
    return jax.random.key(20261212)
