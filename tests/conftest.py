"""Test settings shared by every test module.

Tests that need ``../shared`` (fixtures and real data, too large to commit) take the ``shared_dir``
fixture. It points at ``$COFF_SHARED_DIR`` (default: ``../shared`` beside the repository) and skips
with the reason when the folder is absent, so a fresh clone still passes. ``.ci/run`` sets
``COFF_REQUIRE_SHARED=1``, which turns that skip into a failure.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

import coff  # noqa: F401  (first: it loads libusb for open3d where the system lacks it)

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("COFF_SHARED_DIR", REPO_ROOT.parent / "shared")).resolve()
REQUIRE_SHARED = os.environ.get("COFF_REQUIRE_SHARED", "") not in ("", "0", "false", "False")

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


def _shared_path(*parts: str) -> Path:
    path = SHARED_DIR.joinpath(*parts)
    if not path.exists():
        message = (
            f"needs {path} (shared fixtures/data; set COFF_SHARED_DIR to the folder holding "
            f"fixtures/ and data/)"
        )
        if REQUIRE_SHARED:
            pytest.fail(message + " - COFF_REQUIRE_SHARED is set, so this is a failure", pytrace=False)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _shared_path()


@pytest.fixture(scope="session")
def shared_path():
    """``shared_path("fixtures", "geotransformer_3dmatch")`` -> Path, or skip/fail as above."""
    return _shared_path


@pytest.fixture(scope="session")
def synthetic_tiny(tmp_path_factory):
    """The smallest synthetic benchmark (``coff make-synthetic --size tiny --seed 0``), built once per
    session: (root, GenerationReport)."""
    from coff.data.synthetic import SyntheticConfig, generate

    root = tmp_path_factory.mktemp("synthetic_tiny")
    return root, generate(root, SyntheticConfig.preset("tiny", seed=0), progress=False)


@pytest.fixture(scope="session")
def coff_inputs(shared_path):
    """The coff_3dmatch fixture's model inputs: (pyramid, pixel features, patches, GT transform)."""
    from tests.fixture_utils import load_coff_inputs

    return load_coff_inputs(shared_path("fixtures", "coff_3dmatch"))
