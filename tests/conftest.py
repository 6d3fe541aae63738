import os

import pytest
import torch


def pytest_configure(config):
    # under pytest-xdist (-n N) the workers share the cores: each takes its share of torch's threads
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        torch.set_num_threads(max(1, torch.get_num_threads() // workers))


def pytest_collection_modifyitems(config, items):
    # test_compiled.py first: on a machine with no Inductor cache its compilations take minutes, so
    # under pytest-xdist (--dist loadfile) one worker starts them at once while the others take the
    # rest of the suite (first or last, the suite takes that long alone)
    items.sort(key=lambda item: item.path.name != "test_compiled.py")


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="torch device to run the tests on (cpu, cuda, ...)")


@pytest.fixture(autouse=True)
def _seeded():
    """Every test draws the same random tensors on every run (their tests state properties, but a CI
    failure must replay), whichever xdist worker and order it runs in."""
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def device(request):
    name = request.config.getoption("--device")
    if name.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip(f"--device {name}: CUDA is not available")
    return torch.device(name)
