import os

import jax
import pytest

# the CLI keeps a persistent compilation cache in ~/.cache; tests leave home alone
os.environ.setdefault("ISOJAX_CACHE_DIR", "")

# catch silent broadcasting bugs in the library's array code
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def key():
    return jax.random.key(20261212)
