"""Importing pyg_gorela, and calling it, leaves the process as it was: warnings filters, torch's default dtype and
thread count, torch's global optimizer hooks and the root logger."""

import dataclasses
import json
import os
import os.path as osp
import re
import subprocess
import sys
import warnings

import pytest
from torch.optim.optimizer import _global_optimizer_post_hooks, _global_optimizer_pre_hooks

REPO = osp.dirname(osp.dirname(osp.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), "OMP_NUM_THREADS": "1"}

#: Imports every pyg_gorela module; prints the other modules that came with them, in the order they came.
_LIST_DEPENDENCIES = """
import importlib, json, pkgutil, sys
before = set(sys.modules)
import pyg_gorela
for info in pkgutil.walk_packages(pyg_gorela.__path__, "pyg_gorela."):
    importlib.import_module(info.name)
print(json.dumps([m for m in sys.modules if m not in before and m.split(".")[0] != "pyg_gorela"]))
"""

#: Imports the dependencies first (what they do on import is theirs), then every pyg_gorela module; prints the
#: process state before and after those.
_COMPARE_STATE = """
import importlib, json, logging, pkgutil, sys, warnings
import torch, torch.optim.optimizer as optimizer
for name in json.loads(sys.stdin.read()):
    try:
        importlib.import_module(name)
    except Exception:  # aliases and private modules that only their package can import
        pass

def state():
    root = logging.getLogger()
    return {
        "warnings.filters": [repr(f) for f in warnings.filters],
        "default dtype": str(torch.get_default_dtype()),
        "num threads": torch.get_num_threads(),
        "optimizer post hooks": list(map(repr, optimizer._global_optimizer_post_hooks.values())),
        "optimizer pre hooks": list(map(repr, optimizer._global_optimizer_pre_hooks.values())),
        "root logger": [root.level, root.disabled, list(map(repr, root.handlers)), list(map(repr, root.filters))],
        "logging.disable": logging.root.manager.disable,
    }

before = state()
import pyg_gorela
names = [info.name for info in pkgutil.walk_packages(pyg_gorela.__path__, "pyg_gorela.")]
for name in names:
    importlib.import_module(name)
print(json.dumps({"modules": names, "before": before, "after": state()}))
"""


def _python(code, stdin=""):
    proc = subprocess.run(
        [sys.executable, "-c", code], input=stdin, capture_output=True, text=True, env=ENV, cwd=REPO, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout.strip().splitlines()[-1]


def test_importing_every_module_changes_no_process_state():
    dependencies = _python(_LIST_DEPENDENCIES)
    out = json.loads(_python(_COMPARE_STATE, stdin=dependencies))
    assert {"pyg_gorela.models.map_cache", "pyg_gorela.training.run", "pyg_gorela.cli"} <= set(out["modules"])
    for key, before in out["before"].items():
        assert out["after"][key] == before, key


def test_importing_the_models_registers_no_optimizer_hook():
    # in this process too (whatever else the test session imported): the map cache watches no optimizer
    import pyg_gorela.models  # noqa: F401

    assert not any(
        getattr(hook, "__module__", "").startswith("pyg_gorela")
        for hooks in (_global_optimizer_post_hooks, _global_optimizer_pre_hooks)
        for hook in hooks.values()
    )


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    pytest.importorskip("lightning")
    from pyg_gorela.training import SMOKE

    root = str(tmp_path_factory.mktemp("highway"))
    return dataclasses.replace(
        SMOKE, root=root, num_train=8, num_val=4, max_epochs=1, compare_constant_velocity=False, batch_size=4
    )


def test_train_leaves_the_warnings_filters_as_they_were(smoke, tmp_path):
    import lightning.pytorch  # noqa: F401  (its own filters come with its import)

    from pyg_gorela.training import train

    filters = list(warnings.filters)
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        result = train(dataclasses.replace(smoke, out=str(tmp_path / "run")), print_table=False)
    assert result.global_step == 2
    assert warnings.filters == filters
    # Lightning's advice on 2 batches an epoch and its LeafSpec deprecation come, silenced, during the call
    assert not [w for w in shown if re.search("logging interval|LeafSpec", str(w.message))]
    # and when it raises
    with pytest.raises(FileNotFoundError, match="'resume': no checkpoint at"):
        train(dataclasses.replace(smoke, out=str(tmp_path / "other"), resume=str(tmp_path / "none.ckpt")))
    assert warnings.filters == filters
