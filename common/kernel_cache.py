"""numba's on-disk caches of the project's compiled kernels, dropped when any kernel's source changed.

numba keys a cached function on its own file only, so a kernel that calls one from another file
(``fleet.sample_fleet`` -> ``gp.gp_conditional``, the replay store -> the protocol's check kernels) would keep
running the old callee after that file changed (a faster ``gp_conditional`` once seemed to change nothing for
that reason). The entry points call ``drop_stale_kernel_caches`` before anything runs: the command line
(``deploy.cli.main``, which every process of a run goes through) and the test suite (``tests/conftest.py``).
Importing the package does nothing of the kind: an installed package's sources do not change under it.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

_ROOT = Path(__file__).resolve().parent.parent
_KERNEL_DIRS = ("common/lake", "common/protocol", "replay")  # the folders whose modules hold cached kernels


def drop_stale_kernel_caches(root: Path = _ROOT, kernel_dirs: tuple[str, ...] = _KERNEL_DIRS) -> None:
    """Remove numba's cache files (``*.nbi``, ``*.nbc``) from each folder's ``__pycache__`` unless its stamp
    names the digest of the folders' sources as they are now; then write that stamp."""
    digest = hashlib.sha256()
    folders = [root / d for d in kernel_dirs if (root / d).is_dir()]
    for folder in folders:
        for source in sorted(folder.glob("*.py")):
            digest.update(source.name.encode())
            digest.update(source.read_bytes())
    stamp = digest.hexdigest()
    for folder in folders:
        cache = folder / "__pycache__"
        mark = cache / "kernel-sources.sha256"
        try:
            if mark.read_text() == stamp:
                continue
        except OSError:
            pass
        try:
            for stale in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
                stale.unlink(missing_ok=True)
            cache.mkdir(exist_ok=True)
            mark.write_text(stamp)
        except OSError:  # a read-only install: numba then does not cache there either
            pass

