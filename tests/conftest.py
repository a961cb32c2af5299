"""Test-wide settings: smoke budget, private result/cache folders, no network, fixed hypothesis seed."""

import os
import socket

# make test runs two pytest-xdist workers on two cores: one torch/OpenMP thread each (here, before
# torch is imported, and for the kernels and processes they start), or four threads fight for two cores
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "apr", derandomize=True, deadline=None, max_examples=60,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("apr")


@pytest.fixture(autouse=True, scope="session")
def _smoke_env(tmp_path_factory):
    os.environ["APR_BUDGET"] = "smoke"
    # always private: the Makefile exports APR_RESULTS_DIR for the book, and tests must never
    # leave smoke-budget results where the book reads them
    os.environ["APR_RESULTS_DIR"] = str(tmp_path_factory.mktemp("results"))
    os.environ.setdefault("APR_SMALL_HOME", str(tmp_path_factory.mktemp("apr_home")))
    yield


_real_connect = socket.socket.connect


def _guarded_connect(self, address):
    host = address[0] if isinstance(address, tuple) else address
    if isinstance(host, str) and (host.startswith("127.") or host in ("localhost", "::1", "")):
        return _real_connect(self, address)
    if self.family == getattr(socket, "AF_UNIX", None):
        return _real_connect(self, address)
    raise RuntimeError(f"tests must not use the network (tried to connect to {address!r})")


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setattr(socket.socket, "connect", _guarded_connect)
    yield
