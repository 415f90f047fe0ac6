"""numba's cache of the compiled kernels is emptied when any kernel source changes."""

from __future__ import annotations

import shutil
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
