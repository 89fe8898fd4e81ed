"""The bad-input table (issue 11): every way a user can hand the CLI something unusable.

Each case runs one ``coff`` command on inputs built in ``tmp_path`` and checks the exact exit code and
that stderr is ONE line starting with ``error:`` (no traceback) that names the problem (the file, field
or key; expected vs found); only progress lines (``[  0.3 s] ...``) may come before it. A registration that runs but must not be trusted instead exits 0 with a
flagged failure (``success`` false, ``reason`` non-empty) in its ``--out`` JSON.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

import coff  # noqa: F401  (first: it loads libusb for open3d where the system lacks it)
from coff.cli.main import main
from tests.conftest import REPO_ROOT

EXAMPLE = REPO_ROOT / "examples" / "synthetic_pair"


@dataclass
class Case:
    id: str
    argv: Callable[[Path], list]        # tmp_path -> arguments after `coff`
    code: int = 2                       # the exact exit code
    expect: tuple[str, ...] = ()        # substrings of the one stderr line (case-insensitive)
    absent: tuple[str, ...] = ()        # substrings it must not hold
    before_work: bool = False           # refused before the registration runs (nothing on stdout)
    flagged: bool = False               # runs; the --out JSON is a flagged failure


# ------------------------------------------------------------------------------------ input builders
def points(n: int = 2000, scale: float = 2.0, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, 3)) * scale).astype(np.float32)


def npy(d: Path, name: str, array) -> Path:
    np.save(d / name, array, allow_pickle=True)
    return d / name


def good(d: Path, name: str = "good.npy") -> Path:
    return d / name if (d / name).exists() else npy(d, name, points(seed=1))


def write(d: Path, name: str, content: bytes | str) -> Path:
    path = d / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def ply(d: Path, name: str, keep: float = 1.0) -> Path:
    import open3d as o3d

    path = d / name
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points().astype(float))),
                             write_ascii=False)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


def npz(d: Path, name: str, **arrays) -> Path:
    np.savez(d / name, **arrays)
    return d / name


def ckpt(d: Path, name: str, content) -> Path:
    torch.save(content, d / name)
    return d / name


def reg(d: Path, ref: Path | None = None, src: Path | None = None, *rest) -> list:
    """`coff register REF SRC ...` with good clouds where none is given."""
    return ["register", ref or good(d), src or good(d, "good_src.npy"), *rest]


def pair(d: Path, edit: Callable[[dict], None] | None = None, remove: str | None = None) -> Path:
    """A copy of examples/synthetic_pair with ``edit`` applied to ref_views.json and ``remove`` deleted."""
    folder = d / "pair"
    if not folder.exists():
        shutil.copytree(EXAMPLE, folder)
    if edit is not None:
        data = json.loads((folder / "ref_views.json").read_text())
        edit(data)
        (folder / "ref_views.json").write_text(json.dumps(data))
    if remove is not None:
        (folder / remove).unlink()
    return folder


def views(d: Path, edit=None, remove=None, ref_views: str | None = "ref_views.json",
          src_views: str | None = "src_views.json", extra: tuple = ()) -> list:
    """`coff register ref.npz src.npz [EXTRA] --ref-views ... --src-views ...` on the (edited) example pair."""
    folder = pair(d, edit, remove)
    argv = ["register", folder / "ref.npz", folder / "src.npz", *extra]
    if ref_views:
        argv += ["--ref-views", folder / ref_views]
    if src_views:
        argv += ["--src-views", folder / src_views]
    return argv


def set_top(key: str, value):
    def edit(data):
        data[key] = value
    return edit


def pose(change: Callable[[np.ndarray], None]):
    def edit(data):
        m = np.array(data["views"][0]["camera_to_world"], dtype=float)
        change(m)
        data["views"][0]["camera_to_world"] = m.tolist()
    return edit


def stretch(m: np.ndarray) -> None:
    m[:3, :3] *= 2.0  # not a rotation: scales by 2


def nan_translation(m: np.ndarray) -> None:
    m[0, 3] = np.nan


def line_cloud(d: Path, name: str, shift: float = 0.0) -> Path:
    line = np.zeros((400, 3), dtype=np.float32)
    line[:, 0] = np.linspace(0.0, 4.0, 400)
    line[:, 2] += shift
    return npy(d, name, line)


def folder_dataset(d: Path) -> Path:
    """A valid `dataset=folder` root with one pair."""
    (d / "ds" / "fragments").mkdir(parents=True, exist_ok=True)
    npy(d / "ds" / "fragments", "a.npy", points(seed=2))
    npy(d / "ds" / "fragments", "b.npy", points(seed=2))
    write(d / "ds", "pairs.csv", "ref,src\na.npy,b.npy\n")
    return d / "ds"


def dirs(d: Path, *names: str) -> list[Path]:
    for name in names:
        (d / name).mkdir(parents=True, exist_ok=True)
    return [d / name for name in names]


# ------------------------------------------------------------------------------------------- the table
CASES = [
    # --- coff register: the point clouds
    Case("register-missing-ref", lambda d: reg(d, d / "absent.ply"), expect=("absent.ply", "no such file")),
    Case("register-missing-src", lambda d: reg(d, None, d / "gone.npy"), expect=("gone.npy", "no such file")),
    Case("register-directory", lambda d: reg(d, dirs(d, "cloud_dir")[0]), expect=("cloud_dir", "directory")),
    Case("register-extension", lambda d: reg(d, write(d, "cloud.xyz", "0 0 0\n")),
         expect=("cloud.xyz", "unsupported", ".xyz", ".ply")),
    Case("register-empty-npy", lambda d: reg(d, npy(d, "empty.npy", np.zeros((0, 3), np.float32))),
         expect=("empty.npy", "empty")),
    Case("register-shape-n2", lambda d: reg(d, npy(d, "flat.npy", points()[:, :2])),
         expect=("flat.npy", "(N, 3)", "(2000, 2)")),
    Case("register-nan", lambda d: reg(d, npy(d, "nan.npy", np.r_[points(), [[np.nan, 0, 0]]])),
         expect=("nan.npy", "NaN", "1 of 2001")),
    Case("register-millimetres", lambda d: reg(d, npy(d, "mm.npy", points(scale=2000.0))),
         expect=("mm.npy", "millimetres")),
    Case("register-corrupt-ply", lambda d: reg(d, write(d, "corrupt.ply", os.urandom(4096))),
         expect=("corrupt.ply", "cannot read")),
    Case("register-truncated-ply", lambda d: reg(d, ply(d, "truncated.ply", keep=0.6)),
         expect=("truncated.ply", "truncated", "2000 points")),
    Case("register-npz-keys", lambda d: reg(d, npz(d, "keys.npz", colors=points(), normals=points())),
         expect=("keys.npz", "xyz", "points", "colors", "normals")),
    Case("register-object-npy", lambda d: reg(d, npy(d, "object.npy", np.array([{"x": 1}, None], dtype=object))),
         expect=("object.npy", "object")),
    Case("register-three-points", lambda d: reg(d, npy(d, "three.npy", points(3, scale=0.01))),  # one voxel
         expect=("three.npy", "3 points", "voxel")),
    # --- coff register: outputs, checked before any work
    Case("register-out-suffix", lambda d: reg(d, None, None, "--out", d / "result.txt"),
         expect=("--out", "result.txt", ".json", ".npz"), before_work=True),
    Case("register-out-missing-dir", lambda d: reg(d, None, None, "--out", d / "no_dir" / "r.json"),
         expect=("--out", "no_dir"), before_work=True),
    Case("register-out-parent-is-file", lambda d: reg(d, None, None, "--out", write(d, "afile", "x") / "r.json"),
         expect=("--out", "afile"), before_work=True),
    Case("register-plot-suffix", lambda d: reg(d, None, None, "--plot", d / "pic.jpg"),
         expect=("--plot", "pic.jpg", ".png"), before_work=True),
    Case("register-plot-missing-dir", lambda d: reg(d, None, None, "--plot", d / "no_dir" / "pic.png"),
         expect=("--plot", "no_dir"), before_work=True),
    # --- coff register: config overrides
    Case("register-unknown-estimator", lambda d: reg(d, None, None, "estimator=nope"),
         expect=("estimator", "nope", "ransac", "svd"), absent=("search path", "provider="), before_work=True),
    Case("register-unknown-model", lambda d: reg(d, None, None, "model=nope"),
         expect=("model", "nope", "feature_matching"), absent=("search path",), before_work=True),
    Case("register-bad-type", lambda d: reg(d, None, None, "estimator.max_iterations=abc"),
         expect=("estimator.max_iterations", "int", "abc"), before_work=True),
    Case("register-unknown-key", lambda d: reg(d, None, None, "estimator.bogus=1"),
         expect=("estimator.bogus",), before_work=True),
    Case("register-override-without-value", lambda d: reg(d, None, None, "estimator"),
         expect=("estimator", "key=value"), before_work=True),
    # --- coff register: models and checkpoints
    Case("register-learned-without-checkpoint", lambda d: reg(d, None, None, "model=geotransformer"),
         expect=("geotransformer", "--checkpoint"), absent=("ships no pretrained weights",), before_work=True),
    Case("register-checkpoint-missing", lambda d: reg(d, None, None, "--checkpoint", d / "nope.pth"),
         expect=("nope.pth", "no such file"), before_work=True),
    Case("register-checkpoint-not-torch", lambda d: reg(d, None, None, "--checkpoint", write(d, "text.pth", "hello")),
         expect=("text.pth", "cannot be read"), before_work=True),
    Case("register-checkpoint-other-architecture",
         lambda d: reg(d, None, None, "--checkpoint",
                       ckpt(d, "predator.pth", {"encoder_blocks.0.KPConv.weights": torch.zeros(15, 1, 64)})),
         expect=("predator.pth", "does not fit", "model=predator"), before_work=True),
    Case("register-checkpoint-unknown-model",
         lambda d: reg(d, None, None, "--checkpoint", ckpt(d, "odd.pth", {"model": {}, "config": {"name": "nope"}})),
         expect=("odd.pth", "nope"), before_work=True),
    Case("register-checkpoint-classical-model",
         lambda d: reg(d, None, None, "model=feature_matching", "--checkpoint",
                       ckpt(d, "w.pth", {"model": {"x": torch.zeros(1)}})),
         expect=("feature_matching", "no weights", "w.pth"), before_work=True),
    Case("register-cuda-without-gpu", lambda d: reg(d, None, None, "--device", "cuda"),
         expect=("cuda", "--device cpu"), before_work=True),
    # --- coff register: camera views JSON
    Case("views-missing-json", lambda d: views(d, ref_views="absent_views.json"),
         expect=("absent_views.json", "not found"), before_work=True),
    Case("views-invalid-json", lambda d: views(d, src_views=None) + ["--src-views", write(d, "bad.json", "{views: [")],
         expect=("bad.json", "JSON"), before_work=True),
    Case("views-no-views-list", lambda d: views(d, set_top("views", {"color": "a.png"})),
         expect=("ref_views.json", "'views'"), before_work=True),
    Case("views-zero-intrinsics", lambda d: views(d, set_top("intrinsics", [[0, 0, 0], [0, 0, 0], [0, 0, 1]])),
         expect=("ref_views.json", "intrinsics", "fx", "> 0"), before_work=True),
    Case("views-intrinsics-shape", lambda d: views(d, set_top("intrinsics", [[585, 0], [0, 585]])),
         expect=("ref_views.json", "intrinsics", "3x3", "(2, 2)"), before_work=True),
    Case("views-principal-point-outside",
         lambda d: views(d, set_top("intrinsics", [[585, 0, 1000], [0, 585, 240], [0, 0, 1]])),
         expect=("ref_views.json", "principal point", "1000", "640"), before_work=True),
    Case("views-non-rigid-pose", lambda d: views(d, pose(stretch)),
         expect=("ref_views.json", "views[0]", "camera_to_world", "rotation"), before_work=True),
    Case("views-nan-pose", lambda d: views(d, pose(nan_translation)),
         expect=("ref_views.json", "views[0]", "camera_to_world", "NaN"), before_work=True),
    Case("views-image-size-mismatch", lambda d: views(d, lambda data: data.update(width=800, height=600)),
         expect=("frame-000060", "640x480", "800x600")),
    Case("views-missing-colour", lambda d: views(d, remove="images/frame-000060.color.jpg"),
         expect=("frame-000060.color.jpg", "not found")),
    Case("views-with-image-free-model", lambda d: views(d, src_views=None, extra=("model=feature_matching",)),
         expect=("feature_matching", "views"), before_work=True),
    Case("views-only-ref", lambda d: views(d, src_views=None),
         expect=("SRC", "views"), before_work=True),
    # --- coff register: runs, but the result must not be trusted
    Case("register-degenerate-line-flagged",
         lambda d: ["register", line_cloud(d, "line.npy"), line_cloud(d, "line2.npy", 0.01), "--no-voxelize",
                    "estimator=svd", "--out", d / "out.json"], code=0, flagged=True),
    Case("register-unrelated-clouds-flagged",
         lambda d: reg(d, npy(d, "a.npy", points(seed=3)), npy(d, "b.npy", points(seed=4)), "--out", d / "out.json"),
         code=0, flagged=True),
    # --- coff eval
    Case("eval-unknown-dataset", lambda d: ["eval", "--dataset", "nope", "--out", d / "run"],
         expect=("dataset", "nope", "threedmatch"), absent=("search path",)),
    Case("eval-missing-root", lambda d: ["eval", "--dataset", "folder", "--out", d / "run"],
         expect=("dataset.root",)),
    Case("eval-root-not-found", lambda d: ["eval", "--dataset", "folder", "--out", d / "run", f"dataset.root={d}/nope"],
         expect=("nope", "not found")),
    Case("eval-limit-not-int", lambda d: ["eval", "--dataset", "folder", "--out", d / "run", "--limit", "abc"],
         expect=("--limit", "abc")),
    Case("eval-limit-zero",
         lambda d: ["eval", "--dataset", "folder", "--out", d / "run", "--limit", "0", f"dataset.root={folder_dataset(d)}"],
         expect=("--limit", "0")),
    Case("eval-checkpoint-missing",
         lambda d: ["eval", "--dataset", "folder", "--out", d / "run", "--checkpoint", d / "nope.pth",
                    f"dataset.root={folder_dataset(d)}"],
         expect=("nope.pth", "no such file")),
    # --- coff build-fragments
    Case("build-fragments-missing-frames", lambda d: ["build-fragments", d / "no_frames", d / "out"],
         expect=("no_frames", "not found")),
    Case("build-fragments-empty-frames", lambda d: ["build-fragments", *dirs(d, "frames"), d / "out"],
         expect=("frames", "frame")),
    Case("build-fragments-zero-frames-per-fragment",
         lambda d: ["build-fragments", *dirs(d, "frames"), d / "out", "--frames-per-fragment", "0"],
         expect=("--frames-per-fragment", "0")),
    Case("build-fragments-bad-split", lambda d: ["build-fragments", *dirs(d, "frames"), d / "out", "--split", "bogus"],
         expect=("--split", "bogus")),
    # --- coff extract-pixel-features
    Case("extract-missing-fragments",
         lambda d: ["extract-pixel-features", "--fragments", d / "no_fragments", "--frames", *dirs(d, "frames"),
                    "--out", d / "out"],
         expect=("no_fragments", "not found")),
    Case("extract-missing-checkpoint",
         lambda d: ["extract-pixel-features", "--fragments", *dirs(d, "fragments"), "--frames", *dirs(d, "frames"),
                    "--out", d / "out", "--checkpoint", d / "absent.pth"],
         expect=("absent.pth", "no such file")),
    # --- coff train (a Hydra app, run in a subprocess)
    Case("train-unknown-experiment", lambda d: ["train", "experiment=nope"],
         expect=("experiment", "nope", "mini_synthetic"), absent=("search path", "HYDRA_FULL_ERROR")),
    Case("train-unknown-key", lambda d: ["train", "experiment=tiny_synthetic", "trainer.bogus=1"],
         expect=("trainer.bogus",), absent=("HYDRA_FULL_ERROR",)),
]


# ---------------------------------------------------------------------------------------------- runner
def run_in_process(argv: list[str], capfd) -> tuple[int, str, str]:
    """``coff ARGV`` in this process, with the interpreter's handling of what escapes ``main``."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse, or a SystemExit(message)
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if not isinstance(exc.code, (int, type(None))):
            print(exc.code, file=sys.stderr)
    except Exception:  # noqa: BLE001 - an uncaught error: exit 1 with a traceback, as `coff` would
        code = 1
        traceback.print_exc()
    out, err = capfd.readouterr()
    return code, out, err


def run_subprocess(argv: list[str], cwd: Path) -> tuple[int, str, str]:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "coff", *argv], capture_output=True, text=True, env=env, cwd=cwd,
                          timeout=300)
    return proc.returncode, proc.stdout, proc.stderr


ERROR_LINE = re.compile(r"^(coff[\w -]*: )?error: ")
PROGRESS_LINE = re.compile(r"^\[\s*\d+(\.\d+)? s\] ")  # `[   0.3 s] read ...`: coff register's progress


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, tmp_path, capfd):
    if case.id == "register-cuda-without-gpu" and torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    argv = [str(a) for a in case.argv(tmp_path)]
    capfd.readouterr()
    code, out, err = run_subprocess(argv, tmp_path) if argv[0] == "train" else run_in_process(argv, capfd)
    report = f"exit {code}\n--- stderr ---\n{err}\n--- stdout ---\n{out[-2000:]}"
    assert code == case.code, report
    assert "Traceback" not in err, report
    if case.flagged:
        result = json.loads((tmp_path / "out.json").read_text())
        assert result["success"] is False and str(result["reason"]).strip(), result
        assert "FAILED" in out, report
        return
    lines = [line for line in err.strip().splitlines() if not PROGRESS_LINE.match(line)]
    assert len(lines) == 1, f"stderr must be one line (besides progress lines), got {len(lines)}\n{report}"
    line = lines[0]
    assert err.strip().endswith(line), f"the error must be the last line\n{report}"
    assert ERROR_LINE.match(line), f"the line must start with 'error:'\n{report}"
    for text in case.expect:
        assert text.lower() in line.lower(), f"{text!r} missing\n{report}"
    for text in case.absent:
        assert text.lower() not in err.lower(), f"{text!r} must not appear\n{report}"
    if case.before_work:  # refused before the registration ran (it prints its result first)
        assert "registration" not in out.lower(), report


def test_the_table_is_large_enough():
    assert len(CASES) >= 40 and len({c.id for c in CASES}) == len(CASES)
    groups = {c.id.split("-")[0] for c in CASES}
    assert {"register", "views", "eval", "build", "extract", "train"} <= groups
