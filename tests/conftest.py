import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread_fixed_rng():
    """Tests run on one torch thread (deterministic and fair to the 2-core machines), each from the same
    global torch RNG state, so that a network initialised without a generator does not depend on which
    tests ran before."""
    torch.set_num_threads(1)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        yield
