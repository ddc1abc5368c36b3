import os

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("CSA_NUM_THREADS", "1")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
