"""Keep numba's on-disk cache honest across modules.

numba invalidates a module's cache (cache=True) only when that module's own file changes,
not when a jitted function it calls from another module does (e.g. greens.remainder_eval
compiled into kernels' loops). drop_stale(...) is called at import time by each module
with such dependencies: it deletes the module's cache files when the source of the module
or of any dependency differs from the one they were compiled from.
"""

from __future__ import annotations

import hashlib
from pathlib import Path


def drop_stale(module_file: str, *depends_on: str) -> None:
    """Delete module_file's numba cache if it or a dependency (file names beside it) changed."""
    here = Path(module_file).resolve()
    name = here.stem
    cache = here.parent / "__pycache__"
    digest = hashlib.sha256()
    for src in (here, *(here.parent / d for d in depends_on)):
        digest.update(src.read_bytes())
    stamp = cache / f"{name}.srchash"
    try:
        if stamp.is_file() and stamp.read_text() == digest.hexdigest():
            return
        for f in cache.glob(f"{name}.*.nb[ic]"):
            f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest.hexdigest())
    except OSError:
        pass  # a read-only install: numba then compiles in memory
