r"""Pretrained weights shipped with the package, as files that cannot run code when opened.

Each ``NAME.pt`` holds what :meth:`~pyg_gorela.models.GoRela.from_checkpoint` reads (the model's
``hyper_parameters`` and ``state_dict``) and the ``datamodule_hyper_parameters`` of its training data, so
that ``gorela evaluate --pretrained NAME`` knows its protocol; ``NAME.json`` holds the metrics the weights
give on a fixed set of scenes (the table of their documentation, checked by the test suite).

===========  ==========================================================================================
``highway``  GoRela of ``gorela train`` (the main job: HighwaySim 4, 768 steps), weights in bfloat16
===========  ==========================================================================================
"""

from __future__ import annotations

import json
import os.path as osp
from typing import Any, Dict

__all__ = ["PRETRAINED", "pretrained_path", "pretrained_metrics"]

#: Name -> what the weights are.
PRETRAINED: Dict[str, str] = {
    "highway": "GoRela trained by the main job (gorela train) on HighwaySim 4",
}

_HERE = osp.dirname(osp.abspath(__file__))


def _check(name: str) -> None:
    if name not in PRETRAINED:
        raise ValueError(f"no pretrained weights named {name!r}; the package ships {sorted(PRETRAINED)}")


def pretrained_path(name: str) -> str:
    r"""The file of the pretrained weights ``name`` (one of :obj:`PRETRAINED`).

    Raises:
        ValueError: ``name`` is not one of :obj:`PRETRAINED`.
        FileNotFoundError: the installed package lacks the file.
    """
    _check(name)
    path = osp.join(_HERE, f"{name}.pt")
    if not osp.isfile(path):
        raise FileNotFoundError(f"the pretrained weights {name!r} are missing from the installed package ({path})")
    return path


def pretrained_metrics(name: str) -> Dict[str, Any]:
    r"""The documented metrics of the pretrained weights ``name``: ``{"dtype", "num_scenes", "sets"}`` with
    ``sets[set_name] = {"scenes": description, "rows": {model: metrics}}`` (written by
    ``examples/make_pretrained.py``)."""
    _check(name)
    with open(osp.join(_HERE, f"{name}.json")) as f:
        return json.load(f)
