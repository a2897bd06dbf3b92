"""numba's compiled kernels (the motion core's, the DH arms' closed forms, the drive bus's), built
into their caches before the processes that load them start.

numba keeps each kernel's machine code in a cache beside its file (`__pycache__/*.nbi, *.nbc`), or
under `NUMBA_CACHE_DIR`, and compiles what has none when the kernel's module is imported: 7 to 10 s
for them all, in every process that finds no cache. A cache knows only its own file's age, yet some
kernels call kernels of other files (the S-curve's step calls time_to_stop's, the bus's segment
process_image's), so one edit can leave another file's cache stale: `drop_stale` drops them all
then. `python -m printserver.kernels` does both, once: `make run`, `make test` and the Docker image
run it; the tests' conftest calls `drop_stale` for pytest run by hand.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parent


def drop_stale() -> bool:
    """Drop every kernel cache in the package when a file with a kernel is newer than one of them;
    whether it did."""
    caches = [f for pattern in ("*.nbi", "*.nbc") for f in PACKAGE.rglob(pattern)]
    if not caches:
        return False
    sources = [f for f in PACKAGE.rglob("*.py") if "numba" in f.read_text(encoding="utf-8")]
    if max(f.stat().st_mtime for f in sources) <= min(f.stat().st_mtime for f in caches):
        return False
    for f in caches:
        f.unlink(missing_ok=True)
    return True


def build() -> None:
    """Import every module with a kernel: each compiles what has no cache, and loads the rest."""
    import printserver.drivers.dh_closed_forms  # noqa: F401
    import printserver.drivers.xyzac_kernel  # noqa: F401
    import printserver.motion.feed_plan  # noqa: F401
    import printserver.worker.machine  # noqa: F401


if __name__ == "__main__":
    drop_stale()
    build()
