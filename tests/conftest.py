import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Tests run on one torch thread: deterministic and fair to the 2-core machines."""
    torch.set_num_threads(1)
    yield
