"""RGB-D fragments the way 3DMatch makes them (SPEC 2.4b), written in the threedmatch layout (SPEC 2.1).

Fragment ``k`` of a sequence is the TSDF fusion of frames ``50k .. 50k+49``, expressed in the camera
frame of frame ``50k``. The default recipe is 3DMatch's own (3dmatch-toolbox ``depth-fusion``, run as
``fuseSceneFragments.m`` does): a 500^3 volume of 6 mm voxels at ``(-1.5, -1.5, 0.5) + i * 0.006``,
truncation 3 cm, depth above 6 m ignored, the pixel of a voxel found by rounding its projection, the
signed distance measured along the ray (``(d - z) * |(x/z, y/z, 1)|``), running float32 averages.
The points are the **voxel positions** with ``|tsdf| < 0.2`` and ``weight > 1``, x fastest, then y,
then z, and then Predator's 2.5 cm subsampling that keeps the first point of each cell
``floor(p / 0.025)``. On the 7-Scenes frames behind 3DMatch's redkitchen this gives 3DMatch's
cloud_bin_0 and cloud_bin_6 back with 99.99 % of the points bit-identical.

The fusion runs on the voxels that can come within the truncation band of some frame (found first
from the back-projected depth), so it needs about 1 GB instead of a dense 500^3 volume.

Inputs (``read_sequences``):

* **3DMatch / 7-Scenes folders**: ``frame-XXXXXX.color.{png,jpg}``, ``frame-XXXXXX.depth.png``
  (uint16, millimetres by default), ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world) and a
  ``camera-intrinsics.txt`` (3x3) in the folder or its parent; a scene folder of ``seq-*`` folders
  is read sequence by sequence with the fragment numbering running on, as 3DMatch's script does.
* **TUM RGB-D folders**: ``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
  (``timestamp tx ty tz qx qy qz qw``, camera-to-world), depth in 1/5000 m. Colour and depth are
  paired by ``associations.txt`` (the output of TUM's ``associate.py``) when present, else each
  depth image takes the nearest colour image within 0.02 s; each frame takes the nearest
  ground-truth pose within 0.02 s, and frames without one are left out. The remaining frames are
  numbered 0, 1, 2, ... in time order. TUM ships no intrinsics file: pass one (or put a
  ``camera-intrinsics.txt`` into the folder).

Output (``build_fragments``), under ``OUT``::

    data/<test|train>/<scene>/cloud_bin_<k>.npz      xyz float32 (N, 3), rgb float32 (N, 3) in [0, 1] (cell mean)
    data/<test|train>/<scene>/cloud_bin_<k>.info.txt "<scene>\\t <seq>\\t <first>\\t <last>\\t" + 4x4 pose of <first>
    image/<scene>/camera-intrinsics.txt
    image/<scene>/<seq>/frame-XXXXXX.{color.png|color.jpg,depth.png,pose.txt}   the views [first, last, middle]
    metadata/split/<split>_3dmatch.txt
    metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/{gt.log,gt.info,gt_overlap.log}   (test split)
    metadata/{3DMatch,3DLoMatch}.pkl (test) or metadata/<train|val>.pkl

Every file is written atomically; a fragment counts as done only when its views, its point file
and (last) its ``.info.txt`` exist, so an interrupted run resumes where it stopped.

The stages, one module each:

* ``frames``: reading RGB-D frame sequences (``read_sequences``), poses, intrinsics, depth and colour;
* ``fusion``: the recipes (``TSDFRecipe``, ``FragmentRecipe``), TSDF fusion (``fuse_tsdf``) and subsampling;
* ``build``: planning fragments, writing their files and ``build_fragments``;
* ``pairs``: pair overlaps, benchmark folders, metadata pkls and split files (``write_scene_metadata``);
* ``progress``: the progress callback type and throttled progress lines.
"""

from coff.data.fragments.build import (FragmentFiles, build_fragments, fragment_done, info_text, pose_text,
                                       view_frame_ids, write_color_png, write_depth_png, write_intrinsics, write_npz,
                                       write_points)
from coff.data.fragments.frames import FrameError, depth_to_metres, read_pose, read_sequences
from coff.data.fragments.fusion import FragmentRecipe, TSDFRecipe, first_point_per_cell, fuse_tsdf, subsample
from coff.data.fragments.pairs import (BENCHMARKS, PLANAR_BENCHMARKS, PairRules, SceneMetadata, read_fragment_points,
                                       read_info, scene_metadata, write_metadata, write_scene_metadata)
from coff.data.fragments.progress import ProgressLines

__all__ = ["BENCHMARKS", "PLANAR_BENCHMARKS", "FragmentFiles", "FragmentRecipe", "FrameError", "PairRules",
           "ProgressLines", "SceneMetadata", "TSDFRecipe", "build_fragments", "depth_to_metres", "first_point_per_cell",
           "fragment_done", "fuse_tsdf", "info_text", "pose_text", "read_fragment_points", "read_info", "read_pose",
           "read_sequences", "scene_metadata", "subsample", "view_frame_ids", "write_color_png", "write_depth_png",
           "write_intrinsics", "write_metadata", "write_npz", "write_points", "write_scene_metadata"]
