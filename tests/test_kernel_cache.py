"""numba's cache of the compiled kernels is emptied when any kernel source changes."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from service.core.kernel_cache import KERNEL_SOURCES, ensure_fresh

CORE = Path(__file__).resolve().parents[1] / "service" / "core"


def test_a_changed_kernel_source_empties_the_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Copies of the kernel sources with a cache of compiled files: the first check stamps and
    empties it, an unchanged tree keeps what is compiled next, and an edit to a callee's file
    alone (the case numba misses) empties it again."""
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    core = tmp_path / "service" / "core"
    (tmp_path / "schemas").mkdir(parents=True)
    core.mkdir(parents=True)
    for name in KERNEL_SOURCES:
        shutil.copy(CORE / name, core / name)
    cache = core / "__pycache__"
    cache.mkdir()

    def compiled() -> list[str]:
        for name in ("wire_kernel.decode_raw-200.py311.nbi", "wire_kernel.decode_raw-200.py311.1.nbc"):
            (cache / name).write_bytes(b"machine code")
        return sorted(p.name for p in cache.glob("*.nb*"))

    compiled()
    assert ensure_fresh(core) is True and not list(cache.glob("*.nb*"))
    kept = compiled()
    assert ensure_fresh(core) is False and sorted(p.name for p in cache.glob("*.nb*")) == kept
    with (core / "batch_kernel.py").open("a") as f:
        f.write("\n# a changed check\n")
    assert ensure_fresh(core) is True and not list(cache.glob("*.nb*"))
    assert (cache / "kernels.sha256").read_text() != ""


def test_a_cache_placed_elsewhere_is_left_to_its_owner(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With NUMBA_CACHE_DIR set the cache is not beside the sources: nothing is touched."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert ensure_fresh(tmp_path / "nowhere") is False


def _unwritable_install(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A copy of the package whose kernel cache beside the sources cannot be made (its
    ``__pycache__`` is a file: refused even to root, as a read-only install is to its user), and
    an environment with no home to cache in (as the systemd unit's dynamic user has none)."""
    pkg = tmp_path / "install"
    for top in ("service", "schemas"):
        shutil.copytree(CORE.parents[1] / top, pkg / top, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "service" / "core" / "__pycache__").write_text("not a directory")
    (tmp_path / "no-home").write_text("a file: nothing can be made under it")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "IMU_ALIGNER_NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "CACHE_DIRECTORY", "PYTHONPATH")}
    env["HOME"] = str(tmp_path / "no-home" / "home")
    env["TMPDIR"] = str(tmp_path / "tmp")
    (tmp_path / "tmp").mkdir()
    return pkg, env


CHECK_ONE_BATCH = """
import numpy as np
from service.core import kernel_cache
from service.core.batch_kernel import check_batch
t = np.array([0.0, 0.01]); a = np.zeros((2, 3)); m = np.full((2, 3), np.nan)
print(bool(check_batch(t, a, a, m)), kernel_cache.CACHE_DIR)
"""


def test_an_install_the_aligner_cannot_write_caches_its_kernels_where_it_can(tmp_path: Path) -> None:
    """The systemd unit's case (a root-owned install, a dynamic user without a home): numba
    finds no place for its cache and refused every kernel (``RuntimeError: cannot cache
    function 'check_batch': no locator available``), so the aligner did not start. Now the
    kernels go to systemd's ``$CACHE_DIRECTORY`` (the unit's ``CacheDirectory=``), else to a
    private directory under the temporary one, where the next start finds them; one that
    another user could write is passed over."""
    pkg, env = _unwritable_install(tmp_path)
    run = lambda e: subprocess.run([sys.executable, "-c", CHECK_ONE_BATCH], cwd=pkg, env=e, capture_output=True, text=True, timeout=120, check=False)  # noqa: E731
    systemd = tmp_path / "var-cache-imu-aligner"
    res = run({**env, "CACHE_DIRECTORY": str(systemd)})
    assert res.returncode == 0, res.stderr
    ok, where = res.stdout.split()
    assert ok == "True" and Path(where).parent == systemd / "kernels", res.stdout
    assert list(Path(where).rglob("batch_kernel.check_batch-*.nbi")), sorted(Path(where).rglob("*"))
    res = run(env)  # no systemd: the temporary directory, this user's alone
    assert res.returncode == 0, res.stderr
    temp = Path(res.stdout.split()[1])
    assert temp.parent == tmp_path / "tmp" and temp.stat().st_mode & 0o777 == 0o700 and list(temp.rglob("*.nbi"))
    shutil.rmtree(temp)
    temp.mkdir(mode=0o777)
    temp.chmod(0o777)  # made by someone else, writable by all: numba would load what they put there
    res = run(env)
    assert res.returncode != 0 and "no writable place for the compiled filter kernels" in res.stderr and "NUMBA_CACHE_DIR" in res.stderr, res.stderr
