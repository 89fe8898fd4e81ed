"""Hostile input files: nothing the project reads unpickles arbitrary objects or runs YAML tags.

Each malicious file's payload would create a marker file when unpickled; every reader must refuse it
with a one-line error naming the file, and the marker must not exist afterwards.
"""

from __future__ import annotations

import os
import pathlib
import pickle
import shlex

import numpy as np
import pytest
import torch

from coff.checkpoints import CheckpointError, embedded_config, load_checkpoint, read_state_dict
from coff.data.datasets.metadata import MetadataError, load_pairs, safe_unpickle
from coff.data.io import PointCloudError, read_points


class TouchMarker:
    """Unpickling it calls ``pathlib.Path.touch(marker)``."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


class ShellTouchMarker(TouchMarker):
    """Unpickling it runs ``touch marker`` in a shell."""

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


PAYLOADS = [TouchMarker, ShellTouchMarker]


@pytest.fixture
def marker(tmp_path) -> pathlib.Path:
    return tmp_path / "MARKER"


def _single_line_naming(exc: BaseException, path: pathlib.Path) -> str:
    message = str(exc)
    assert "\n" not in message, message
    assert str(path) in message, message
    return message


@pytest.mark.parametrize("payload", PAYLOADS)
def test_the_payloads_really_run_code(marker, payload):
    """Guards the tests below: plain pickle.loads of each payload does create the marker."""
    pickle.loads(pickle.dumps(payload(marker)))
    assert marker.exists()


# --- point clouds ----------------------------------------------------------------------------------


@pytest.mark.parametrize("payload", PAYLOADS)
@pytest.mark.parametrize("layout", ["zip", "legacy", "in_dict", "plain_pickle"])
def test_pth_point_cloud(tmp_path, marker, payload, layout):
    path = tmp_path / "evil.pth"
    if layout == "zip":
        torch.save(payload(marker), path)
    elif layout == "legacy":  # the layout of Predator's fragments
        torch.save(payload(marker), path, _use_new_zipfile_serialization=False)
    elif layout == "in_dict":
        torch.save({"points": np.zeros((10, 3)), "extra": payload(marker)}, path)
    else:
        path.write_bytes(pickle.dumps(payload(marker)))
    with pytest.raises(PointCloudError) as info:
        read_points(path)
    message = _single_line_naming(info.value, path)
    assert "refusing to load it" in message or "cannot read" in message
    assert not marker.exists()


def test_pth_refusal_names_the_global(tmp_path, marker):
    path = tmp_path / "evil.pth"
    torch.save(ShellTouchMarker(marker), path)
    with pytest.raises(PointCloudError) as info:
        read_points(path)
    message = _single_line_naming(info.value, path)
    assert "refusing to load it: it is a pickle that needs 'posix.system'" in message
    assert "a pickle can run code when loaded" in message and "weights_only" not in message
    assert not marker.exists()


@pytest.mark.parametrize("payload", PAYLOADS)
def test_npy_object_array(tmp_path, marker, payload):
    path = tmp_path / "evil.npy"
    np.save(path, np.array([payload(marker)], dtype=object), allow_pickle=True)
    with pytest.raises(PointCloudError) as info:
        read_points(path)
    assert "holds Python objects (a pickle), which are not read" in _single_line_naming(info.value, path)
    assert not marker.exists()


def test_npy_that_is_a_pickle(tmp_path, marker):
    path = tmp_path / "evil.npy"
    path.write_bytes(pickle.dumps(TouchMarker(marker)))
    with pytest.raises(PointCloudError) as info:
        read_points(path)
    assert "holds Python objects (a pickle)" in _single_line_naming(info.value, path)
    assert not marker.exists()


@pytest.mark.parametrize("key", ["xyz", "points"])
def test_npz_object_array(tmp_path, marker, key):
    path = tmp_path / "evil.npz"
    np.savez(path, **{key: np.array([TouchMarker(marker)], dtype=object)})
    with pytest.raises(PointCloudError) as info:
        read_points(path)
    message = _single_line_naming(info.value, path)
    assert f"its array '{key}' holds Python objects (a pickle), which are not read" in message
    assert not marker.exists()


# --- checkpoints -----------------------------------------------------------------------------------


@pytest.fixture(params=["inside", "whole"])
def evil_checkpoint(request, tmp_path, marker) -> pathlib.Path:
    path = tmp_path / "evil.pth"
    if request.param == "inside":  # a valid-looking state dict with a payload beside it
        torch.save({"model": {"weight": torch.zeros(2, 2)}, "config": ShellTouchMarker(marker)}, path)
    else:
        torch.save(TouchMarker(marker), path)
    return path


@pytest.mark.parametrize("reader", [
    lambda path: load_checkpoint(torch.nn.Linear(2, 2), path),
    embedded_config,
    read_state_dict,
], ids=["load_checkpoint", "embedded_config", "read_state_dict"])
def test_checkpoint(evil_checkpoint, marker, reader):
    with pytest.raises(CheckpointError) as info:
        reader(evil_checkpoint)
    message = _single_line_naming(info.value, evil_checkpoint)
    assert "refusing to load it: it is a pickle that needs" in message and "weights" in message
    assert not marker.exists()


# --- dataset metadata ------------------------------------------------------------------------------


@pytest.mark.parametrize("payload", PAYLOADS)
@pytest.mark.parametrize("reader", [safe_unpickle, load_pairs], ids=["safe_unpickle", "load_pairs"])
def test_metadata_pkl(tmp_path, marker, payload, reader):
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump([{"pcd0": "test/a/cloud_bin_0.pth", "rotation": payload(marker)}], f)
    with pytest.raises(MetadataError) as info:
        reader(path)
    assert "refusing to unpickle" in _single_line_naming(info.value, path)
    assert not marker.exists()


def test_ambiguity_check_metadata(tmp_path, marker):
    from coff.data.synthetic.ambiguity import check_ambiguity

    path = tmp_path / "metadata" / "3DMatch.pkl"
    path.parent.mkdir()
    with open(path, "wb") as f:
        pickle.dump([{"pcd0": ShellTouchMarker(marker)}], f)
    with pytest.raises(MetadataError) as info:
        check_ambiguity(tmp_path, pkls=("3DMatch",), progress=False)
    _single_line_naming(info.value, path)
    assert not marker.exists()


# --- YAML configs ----------------------------------------------------------------------------------


def _evil_model_config(folder: pathlib.Path, marker: pathlib.Path) -> pathlib.Path:
    path = folder / "model" / "evil.yaml"
    path.parent.mkdir(parents=True)
    command = f"touch {shlex.quote(str(marker))}"
    path.write_text(f'name: feature_matching\nvoxel_size: !!python/object/apply:os.system ["{command}"]\n')
    return path


def test_yaml_config_through_compose_runs_no_code(tmp_path, marker):
    """A user config folder added to Hydra's search path: OmegaConf's YAML loader is a safe one."""
    from coff.config import compose

    path = _evil_model_config(tmp_path / "conf", marker)
    with pytest.raises(Exception) as info:  # noqa: PT011  (which error: see the next test)
        compose("register", [f"hydra.searchpath=[file://{tmp_path / 'conf'}]", "model=evil"])
    assert str(path) in str(info.value)
    assert not marker.exists()


def test_yaml_config_refusal_is_one_config_error_line(tmp_path, marker):
    from coff.config import ConfigError, compose

    path = _evil_model_config(tmp_path / "conf", marker)
    with pytest.raises(ConfigError) as info:
        compose("register", [f"hydra.searchpath=[file://{tmp_path / 'conf'}]", "model=evil"])
    _single_line_naming(info.value, path)


def test_yaml_run_config_of_package_model_runs_no_code(tmp_path, marker):
    import yaml

    from coff.tools.package_model import package

    run_config = tmp_path / "config.yaml"
    run_config.write_text(f'model: !!python/object/apply:os.system ["touch {shlex.quote(str(marker))}"]\n')
    with pytest.raises(yaml.YAMLError):
        package(tmp_path / "model.pth", tmp_path / "out.pth", run_config=run_config)
    assert not marker.exists()


# --- end to end ------------------------------------------------------------------------------------


def test_cli_register_refuses_a_malicious_pth(tmp_path, marker, capsys):
    from coff.cli.main import main

    evil = tmp_path / "evil.pth"
    torch.save(ShellTouchMarker(marker), evil, _use_new_zipfile_serialization=False)
    good = tmp_path / "good.npy"
    np.save(good, np.random.default_rng(0).uniform(-1, 1, (200, 3)).astype(np.float32))
    assert main(["register", str(evil), str(good)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and str(evil) in err, err
    assert not marker.exists()


@pytest.mark.parametrize("reader", [read_points, read_state_dict], ids=["read_points", "read_state_dict"])
def test_a_text_file_named_pth_is_one_line_too(tmp_path, reader):
    """torch reads any bytes as pickle instructions; that refusal is no 'pickle' claim, and one line."""
    path = tmp_path / "notes.pth"
    path.write_text("not a point cloud\nnor a checkpoint\n")
    with pytest.raises((PointCloudError, CheckpointError)) as info:
        reader(path)
    message = _single_line_naming(info.value, path)
    assert "cannot" in message and "refusing" not in message
