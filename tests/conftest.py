"""Every test runs on Warp's CPU device; quiet Warp logs."""
import logging

import pytest
import warp as wp

wp.config.log_level = logging.WARNING


@pytest.fixture(scope="session")
def device():
    return "cpu"
