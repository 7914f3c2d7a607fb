"""Shared test fixtures: where the shared data lives, and skipping loudly when it is absent; the end of a bpy 4.x
session that generated a Rigify rig (:func:`test_retarget_blender.end_bpy4_process`)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not found at {path} (expected ../shared relative to the repo root)")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ``../shared`` folder beside the repository."""
    return _need(SHARED)


@pytest.fixture(scope="session")
def bvh_clips() -> list[Path]:
    """Every BVH clip in ``../shared/data/bvh``."""
    clips = sorted(_need(SHARED / "data" / "bvh").glob("*.bvh"))
    if not clips:
        pytest.skip(f"no .bvh clips in {SHARED / 'data' / 'bvh'}")
    return clips


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    """The BROAD benchmark recordings in ``../shared/data/broad``."""
    return _need(SHARED / "data" / "broad")


_EXIT_STATUS: list[int] = []


def pytest_sessionfinish(session, exitstatus) -> None:
    _EXIT_STATUS.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config) -> None:
    """Last of all (the report written): a bpy 4.x process that generated a Rigify rig ends here, with the
    session's status, as it would otherwise never exit (test_retarget_blender.end_bpy4_process says why)."""
    matrix = sys.modules.get("test_retarget_blender")
    if matrix is not None and _EXIT_STATUS:
        matrix.end_bpy4_process(_EXIT_STATUS[-1])
