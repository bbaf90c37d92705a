"""Fixtures of the training tests."""
import os
import os.path as osp

import pytest
import torch

# One intra-op thread: these tests run many tiny models, for which more threads only add OpenMP spin-waiting
# (on a loaded 2-core machine that made the suite several times slower).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def av2_scenario_dir() -> str:
    here = osp.dirname(osp.abspath(__file__))
    root = os.environ.get("PYG_GORELA_AV2_DIR", osp.join(here, "..", "..", "..", "shared", "data", "av2"))
    dirs = sorted(d for d in os.listdir(root) if osp.isdir(osp.join(root, d))) if osp.isdir(root) else []
    if not dirs:
        pytest.skip(f"real AV2 scenario not found under {root!r} (set PYG_GORELA_AV2_DIR)")
    return osp.join(root, dirs[0])
