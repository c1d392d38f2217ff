"""Re-run the importing tools/ script under the repository's .venv when no venv is active.

The scripts start with `#!/usr/bin/env python3`, Debian's Python, which lacks pbem and the
pinned numpy; pbem lives in .venv (made by run/bootstrap).
"""
import os
import sys


def _reexec():
    """Replace this process by the same script under ROOT/.venv/bin/python, or exit 2."""
    if sys.prefix != sys.base_prefix:
        return
    root = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))
    python = os.path.join(root, ".venv", "bin", "python")
    if os.path.exists(python):
        os.execv(python, [python, sys.argv[0], *sys.argv[1:]])
    try:
        import pbem  # noqa: F401  (installed outside a venv: nothing to do)
    except ImportError:
        sys.stderr.write(f"{os.path.basename(sys.argv[0])}: pbem is not installed; "
                         f"run {root}/run/bootstrap first (it makes .venv)\n")
        sys.exit(2)


_reexec()
