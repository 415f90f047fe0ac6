"""Keep numba's on-disk cache of the compiled kernels from going stale.

numba caches each ``cache=True`` kernel beside its source and checks only that source file's
time stamp and size. A kernel that calls one from another file (``wire_kernel.decode_raw`` calls
``batch_kernel.check_batch``; both estimators' ``run_wire`` call ``wire_kernel``) keeps its
cached machine code, with the old callee inlined, when only the callee's file changes: after an
update the hot path would run yesterday's checks while the model runs today's.

``ensure_fresh`` stamps the cache with a hash of every kernel source (and numba's version); a
different stamp empties the cache before anything compiled is loaded, and the next call
compiles afresh (≈35 s on this machine, once). Called when ``service.core`` is imported.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

KERNEL_SOURCES = ("batch_kernel.py", "wire_kernel.py", "mekf_kernel.py", "paper_kernel.py", "../../schemas/limits.py")
_STAMP = "kernels.sha256"


def sources_hash(core: Path) -> str:
    """SHA-256 over the kernel sources (``schemas/limits.py`` is compiled in as constants) and
    numba's version."""
    import numba

    h = hashlib.sha256(numba.__version__.encode())
    for name in KERNEL_SOURCES:
        h.update((core / name).read_bytes())
    return h.hexdigest()


def ensure_fresh(core: Path | None = None) -> bool:
    """Empty ``service/core/__pycache__``'s numba files when the kernel sources changed since they
    were compiled; returns whether it did. Leaves alone a cache placed elsewhere
    (``NUMBA_CACHE_DIR``: its owner's to manage) and a read-only install."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return False
    core = core or Path(__file__).resolve().parent
    cache = core / "__pycache__"
    stamp = cache / _STAMP
    want = sources_hash(core)
    try:
        if stamp.read_text() == want:
            return False
    except OSError:
        pass
    try:
        cache.mkdir(exist_ok=True)
        for pattern in ("*.nbi", "*.nbc"):
            for f in cache.glob(pattern):
                f.unlink(missing_ok=True)
        tmp = cache / f"{_STAMP}.{os.getpid()}"
        tmp.write_text(want)
        tmp.replace(stamp)  # atomic: a concurrent start sees the old stamp or the new one
    except OSError:
        return False
    return True
