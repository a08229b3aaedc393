import os
from pathlib import Path

import pytest

# Installed third-party plugins stay out of the tests unless a test asks for them.
os.environ.setdefault("GRASPAUDIT_LOAD_PLUGINS", "")

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
PEER_DIR = SHARED / "peer" / "skumra-grconvnet3-rgbd-ch16"
PEER_MODEL = PEER_DIR / "epoch_30_iou_0.97"
PEER_OUTPUTS = PEER_DIR / "reference_outputs.npz"


def pytest_configure(config):
    import torch

    torch.set_num_threads(2)


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module: on shared CPUs, two threads contending with other work
    run small convolutions up to 50x slower than one."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def peer_model():
    if not PEER_MODEL.exists():
        pytest.fail(f"the peer model {PEER_MODEL} is missing: ../shared must sit beside the repository")
    from graspaudit.modelfile import load_model

    return load_model(PEER_MODEL)


@pytest.fixture(scope="session")
def peer_outputs():
    import numpy as np

    return np.load(PEER_OUTPUTS)
