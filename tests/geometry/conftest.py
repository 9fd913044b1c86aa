"""The geometry tests' known values are float64: the default dtype for each test, then restored."""

import pytest
import torch


@pytest.fixture(autouse=True)
def float64_by_default():
    # exact known values; restored so later test modules keep float32
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)
