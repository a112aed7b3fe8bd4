import pytest
import torch


@pytest.fixture(autouse=True)
def _deterministic_cpu():
    """Each test starts from the same global seed; CPU only, one thread per xdist worker."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    yield
