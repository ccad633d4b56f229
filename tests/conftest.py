"""Shared test configuration: hypothesis profiles ``dev`` and ``ci``; one torch thread.

The tests use small networks, for which two threads under load cost far more in
synchronisation (about 3 ms per tiny op instead of 22 us, measured) than they gain.
"""

import os

import torch
from hypothesis import HealthCheck, settings

torch.set_num_threads(1)

settings.register_profile("dev", max_examples=50, deadline=None)
settings.register_profile(
    "ci",
    max_examples=100,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci" if os.environ.get("CI") else "dev")
