"""Keep numba's on-disk cache of the compiled kernels from going stale.

numba caches each ``cache=True`` kernel beside its source and checks only that source file's
time stamp and size. A kernel that calls one from another file (``wire_kernel.decode_raw`` calls
``batch_kernel.check_batch``; both estimators' ``run_wire`` call ``wire_kernel``) keeps its
cached machine code, with the old callee inlined, when only the callee's file changes: after an
update the hot path would run yesterday's checks while the model runs today's.

``ensure_fresh`` stamps the cache with a hash of every kernel source (and numba's version); a
different stamp empties the cache before anything compiled is loaded, and the next call
compiles afresh (≈35 s on this machine, once). Called when ``service.core`` is imported.

Where the cache is (``cache_dir``): beside the sources when that can be written, as numba
does. An install the aligner cannot write (a package in ``/opt`` owned by root, run by the
systemd unit's dynamic user with a read-only system and no home) has no place numba finds by
itself, and numba then refuses every ``cache=True`` kernel: the aligner did not start
(``RuntimeError: cannot cache function 'check_batch': no locator available``). The cache then
goes to the first place that can be written, and ``NUMBA_CACHE_DIR`` says so to numba: systemd's
``$CACHE_DIRECTORY`` (the unit's ``CacheDirectory=``, kept across restarts), else
``$XDG_CACHE_HOME`` or ``~/.cache``, else the temporary directory (compiled again after a
reboot), each under ``imu-aligner/kernels/<install>`` and owned by this user alone (numba loads
its cache files with pickle). A ``NUMBA_CACHE_DIR`` set by whoever runs the aligner is theirs:
left as it is and unchecked.
"""

from __future__ import annotations

import hashlib
import os
import stat
import sys
import tempfile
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


# NUMBA_CACHE_DIR as ``cache_dir`` set it (a child process inherits it and is still ours to check)
_OURS_ENV = "IMU_ALIGNER_NUMBA_CACHE_DIR"


def _writable(d: Path, private: bool) -> bool:
    """Whether files can be made in ``d`` (created if missing); ``private``: it is also this
    user's own and writable by no one else (and made so when created)."""
    try:
        if private:
            d.mkdir(parents=True, exist_ok=True, mode=0o700)
            st = d.stat()
            if st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
                return False
        else:
            d.mkdir(exist_ok=True)
        with tempfile.TemporaryFile(dir=d):
            pass
        return True
    except OSError:
        return False


def cache_candidates(core: Path) -> list[Path]:
    """Where the compiled kernels may go, in order (module docstring)."""
    install = hashlib.sha256(str(core.resolve()).encode()).hexdigest()[:12]  # two installs do not share one
    places = [core / "__pycache__"]
    systemd = os.environ.get("CACHE_DIRECTORY", "").split(":")[0]
    if systemd:
        places.append(Path(systemd) / "kernels" / install)
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    places.append(Path(xdg) / "imu-aligner" / "kernels" / install)
    # one level under the (sticky) temporary directory: no parent another user could swap
    places.append(Path(tempfile.gettempdir()) / f"imu-aligner-kernels-{os.getuid()}-{install}")
    return places


def _tell_numba(place: Path | None) -> None:
    """Set (or, for the cache beside the sources, clear) the NUMBA_CACHE_DIR that numba reads."""
    if place is None:
        os.environ.pop("NUMBA_CACHE_DIR", None)
        os.environ.pop(_OURS_ENV, None)
    else:
        os.environ["NUMBA_CACHE_DIR"] = os.environ[_OURS_ENV] = str(place)
    if "numba" in sys.modules:  # read at numba's import: tell it again
        from numba.core import config

        config.reload_config()


def cache_dir(core: Path | None = None) -> Path | None:
    """The directory of the compiled kernels, chosen (module docstring) and told to numba:
    when it is not beside the sources, by ``NUMBA_CACHE_DIR``, before numba reads it. None: a
    ``NUMBA_CACHE_DIR`` of its owner's. Raises RuntimeError when no place can be written."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given and given != os.environ.get(_OURS_ENV):
        return None
    core = core or Path(__file__).resolve().parent
    places = cache_candidates(core)
    for i, place in enumerate(places):
        if _writable(place, private=i > 0):
            if i > 0 or given:  # ours, or ours inherited from a parent process of another install
                _tell_numba(place if i > 0 else None)
            return place
    raise RuntimeError("no writable place for the compiled filter kernels (tried " + ", ".join(map(str, places)) + "): set NUMBA_CACHE_DIR to a directory this user may write")


CACHE_DIR: Path | None = None  # where ``ensure_fresh`` found the cache (None: NUMBA_CACHE_DIR's owner's)


def kernels_cached(pattern: str) -> bool:
    """Whether the cache holds a compiled kernel whose index file matches ``pattern`` (for
    example ``mekf_kernel.run_wire-*.nbi``; it may still be stale)."""
    where = CACHE_DIR or (Path(os.environ["NUMBA_CACHE_DIR"]) if os.environ.get("NUMBA_CACHE_DIR") else None)
    return where is not None and any(where.rglob(pattern))


def ensure_fresh(core: Path | None = None) -> bool:
    """Empty the compiled kernels' cache (``cache_dir``) when the kernel sources changed since
    they were compiled; returns whether it did. Leaves alone a cache placed elsewhere by its
    owner (``NUMBA_CACHE_DIR``)."""
    global CACHE_DIR
    core = core or Path(__file__).resolve().parent
    cache = cache_dir(core)
    CACHE_DIR = cache
    if cache is None:
        return False
    stamp = cache / _STAMP
    want = sources_hash(core)
    try:
        if stamp.read_text() == want:
            return False
    except OSError:
        pass
    try:  # ``cache_dir`` made the directory
        for pattern in ("*.nbi", "*.nbc"):
            for f in cache.rglob(pattern):  # beside the sources flat; under NUMBA_CACHE_DIR by source path
                f.unlink(missing_ok=True)
        tmp = cache / f"{_STAMP}.{os.getpid()}"
        tmp.write_text(want)
        tmp.replace(stamp)  # atomic: a concurrent start sees the old stamp or the new one
    except OSError:
        return False
    return True
