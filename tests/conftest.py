import pytest
import torch


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="torch device to run the tests on (cpu, cuda, ...)")


@pytest.fixture(scope="session")
def device(request):
    name = request.config.getoption("--device")
    if name.startswith("cuda") and not torch.cuda.is_available():
        pytest.skip(f"--device {name}: CUDA is not available")
    return torch.device(name)
