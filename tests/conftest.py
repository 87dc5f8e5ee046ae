"""The suite's start: numba's caches of kernels whose sources changed are dropped before any test runs one
(``common.kernel_cache``; the command line does the same for every process it starts)."""

from common.kernel_cache import drop_stale_kernel_caches


def pytest_configure(config) -> None:
    drop_stale_kernel_caches()
