"""Opening a file never runs its code: crafted checkpoints and map caches whose payload would create a marker
file are refused with one line naming the file and the type, and the marker never appears; the settings the
library saves are plain values."""

import dataclasses
import os
import pathlib
import pickle
import re

import numpy as np
import pytest
import torch

from pyg_gorela.models import CheckpointError, GoRela, MapCache, UnsafeCheckpointError
from pyg_gorela.models.checkpoint import read_checkpoint
from pyg_gorela.serialization import UnsafeFileError, plain_value, safe_load


class TouchMarker:
    """Unpickling this runs ``os.system("touch <marker>")``, as a file sent by an attacker would."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class TouchPath:
    """The same through ``pathlib`` (whose ``PosixPath`` checkpoints may hold): ``Path(marker).touch()``."""

    def __init__(self, marker):
        self.marker = pathlib.Path(marker)

    def __reduce__(self):
        return pathlib.Path.touch, (self.marker,)


def tiny_model():
    torch.manual_seed(0)
    return GoRela(hidden_channels=8, num_future_steps=30, num_lane_layers=1, num_scene_layers=1, num_decoder_layers=1)


@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "model.ckpt"
    tiny_model().save_checkpoint(path)
    return path


def evil_checkpoint(checkpoint, where, payload):
    ckpt = torch.load(checkpoint, weights_only=True)
    if where == "hyper_parameters":
        ckpt["hyper_parameters"]["model_kwargs"]["hidden_channels"] = payload
    elif where == "datamodule_hyper_parameters":
        ckpt["datamodule_hyper_parameters"] = {"dataset": "highway", "highway_kwargs": {"seed": payload}}
    else:  # among the tensors
        ckpt["state_dict"]["model.extra"] = payload
    path = checkpoint.parent / "evil.ckpt"
    torch.save(ckpt, path)
    return path


@pytest.mark.parametrize("payload", [TouchMarker, TouchPath])
def test_the_payload_is_real(checkpoint, tmp_path, payload):
    # the control: an unrestricted load of the crafted file runs its code
    marker = tmp_path / "PWNED"
    path = evil_checkpoint(checkpoint, "hyper_parameters", payload(marker))
    assert not marker.exists()
    torch.load(path, weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("where", ["hyper_parameters", "datamodule_hyper_parameters", "state_dict"])
@pytest.mark.parametrize("payload", [TouchMarker, TouchPath])
def test_crafted_checkpoint_is_refused_and_never_runs(checkpoint, tmp_path, where, payload):
    marker = tmp_path / "PWNED"
    path = evil_checkpoint(checkpoint, where, payload(marker))
    refused = r"refused to open checkpoint '{}': it holds a '{}', which is not a tensor".format(
        re.escape(str(path)), "posix.system" if payload is TouchMarker else r"[\w.]+"
    )
    for load in (GoRela.from_checkpoint, read_checkpoint):
        with pytest.raises(UnsafeCheckpointError, match=refused) as info:
            load(path)
        message = str(info.value)
        assert "\n" not in message and "see 'Opening files safely' in docs/model.md" in message
        assert isinstance(info.value, CheckpointError) and isinstance(info.value, UnsafeFileError)
    from pyg_gorela.datasets import protocol_from_checkpoint

    with pytest.raises(UnsafeCheckpointError, match=refused):
        protocol_from_checkpoint(str(path))
    assert not marker.exists()


def test_crafted_map_cache_is_refused_and_never_runs(tmp_path, lane_graph):
    model = tiny_model().eval()
    with torch.no_grad():
        model.cache_map(lane_graph).save(tmp_path / "cache.pt")
    state = torch.load(tmp_path / "cache.pt", weights_only=True)
    marker = tmp_path / "PWNED"
    state["embedding"] = TouchMarker(marker)
    torch.save(state, tmp_path / "evil.pt")
    with pytest.raises(
        UnsafeFileError,
        match=re.escape(f"refused to open map cache '{tmp_path / 'evil.pt'}': it holds a 'posix.system', which is"),
    ):
        MapCache.load(tmp_path / "evil.pt")
    assert not marker.exists()
    # the normal cache still loads
    torch.testing.assert_close(MapCache.load(tmp_path / "cache.pt").embedding, model.cache_map(lane_graph).embedding)


def test_safe_load_reasons_are_one_line(tmp_path):
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    with pytest.raises(pickle.UnpicklingError, match=r"^Unsupported operand \d+$"):
        safe_load(str(tmp_path / "notes.txt"))
    torch.save({"x": torch.ones(2), "n": 3, "s": "a", "t": (1.0, None)}, tmp_path / "plain.pt")
    assert safe_load(str(tmp_path / "plain.pt"))["t"] == (1.0, None)


def test_checkpoints_of_older_code_are_refused_by_name(checkpoint, tmp_path):
    # data settings as older code saved them (a pathlib root, HighwaySim's config data classes): the current
    # code saves plain values, and no allow-list lets anything else be built
    from pyg_gorela.sim import HighwayMapConfig

    ckpt = torch.load(checkpoint, weights_only=True)
    for name, value in (("PosixPath", pathlib.Path(tmp_path / "hs")), ("HighwayMapConfig", HighwayMapConfig())):
        ckpt["datamodule_hyper_parameters"] = {"dataset": "highway", "root": value}
        torch.save(ckpt, tmp_path / "old.ckpt")
        with pytest.raises(UnsafeCheckpointError, match=name):
            read_checkpoint(tmp_path / "old.ckpt")
        with pytest.raises(UnsafeCheckpointError, match=name):
            GoRela.from_checkpoint(tmp_path / "old.ckpt")


def test_plain_value():
    @dataclasses.dataclass
    class Config:
        size: tuple = (1, 2)

    value = {"a": np.float32(0.5), "b": [np.int64(3), pathlib.Path("/x")], "c": Config(), "d": None}
    plain = plain_value(value, "settings")
    assert plain == {"a": 0.5, "b": [3, "/x"], "c": {"size": (1, 2)}, "d": None}
    assert type(plain["a"]) is float and type(plain["b"][0]) is int
    with pytest.raises(ValueError, match=r"settings\['f'\] is a builtins.function: a checkpoint's settings hold"):
        plain_value({"f": lambda: 0}, "settings")
    with pytest.raises(ValueError, match=r"settings must have string keys to be saved, got the key 1"):
        plain_value({1: 2}, "settings")
    with pytest.raises(ValueError, match=r"x is a numpy.ndarray"):
        plain_value(np.zeros(3), "x")
