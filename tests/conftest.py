"""Fixtures shared by the whole suite."""

import os
import os.path as osp

import pytest

REPO = osp.dirname(osp.dirname(osp.abspath(__file__)))


@pytest.fixture(scope="session")
def av2_scenario_dir() -> str:
    """The real AV2 scenario, read from outside the repository:
    ``$PYG_GORELA_AV2_DIR`` or ``<repo>/../shared/data/av2``."""
    root = os.environ.get("PYG_GORELA_AV2_DIR", osp.join(REPO, "..", "shared", "data", "av2"))
    dirs = sorted(d for d in os.listdir(root) if osp.isdir(osp.join(root, d))) if osp.isdir(root) else []
    if not dirs:
        pytest.skip(f"real AV2 scenario not found under {root!r} (set PYG_GORELA_AV2_DIR)")
    return osp.join(root, dirs[0])
