"""Shared fixtures: the mesh cache folder (PBEM_MESH_DIR) for in-process and `pbem` runs.

Tests marked `slow` (validation runs, long cell runs, MPI runs, convergence studies) are
left out of the quick run `run/tests -m "not slow"`; the full suite runs them all.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def mesh_cache(tmp_path_factory) -> Path:
    """Return the session's mesh cache folder, shared by every test that only reads or fills it.

    Cached meshes are keyed by everything that determines them and read back bit-identical
    to freshly generated ones, so sharing one folder changes no result, only the gmsh time.
    """
    return tmp_path_factory.getbasetemp() / "meshes"


@pytest.fixture
def mesh_dir(mesh_cache, monkeypatch) -> Path:
    """Point PBEM_MESH_DIR at the session's mesh cache for this test; return the folder."""
    monkeypatch.setenv("PBEM_MESH_DIR", str(mesh_cache))
    return mesh_cache


@pytest.fixture
def own_mesh_dir(tmp_path, monkeypatch) -> Path:
    """Point PBEM_MESH_DIR at an empty tmp_path / "meshes" of this test's own; return it.

    For tests that look at what the cache holds (written, cached, generated again).
    """
    path = tmp_path / "meshes"
    monkeypatch.setenv("PBEM_MESH_DIR", str(path))
    return path


@pytest.fixture
def cli_env(mesh_cache) -> dict[str, str]:
    """Return os.environ with PBEM_MESH_DIR at the session's mesh cache, for subprocess runs."""
    return dict(os.environ, PBEM_MESH_DIR=str(mesh_cache))
