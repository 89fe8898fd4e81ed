"""The stacked multi-level point pyramid of one ref/src pair (SPEC 3.3).

Three building blocks, all on CPU and all in float32 arithmetic where the official C++ extension uses it:

* :func:`grid_subsample` - barycentre grid subsampling (the official ``grid_subsampling`` rule, in numpy);
* :func:`radius_neighbors` - stacked, strict radius search with the official truncation/padding layout;
* :func:`build_pyramid` - the pyramid the KPConv-FPN backbone consumes, as a :class:`~coff.containers.PointPyramid`;

plus :func:`calibrate_neighbor_limits`, the official ``calibrate_neighbors_stack_mode`` procedure.

Parity with the official pipeline (checked against ``fixtures/geotransformer_3dmatch/pyramid.npz``)
------------------------------------------------------------------------------------------------------
* Grid subsampling uses the same float32 arithmetic (origin, voxel indices, uint64 keys incl. the wrap-around of a
  voxel index of -1, running float32 sum in input order, multiply by ``float32(1/count)``), so given the same input
  *order* it reproduces the official points, keys and counts bit-exactly (checked on both 3DMatch fixtures). The
  output *order* is deliberately different: voxels are emitted in increasing (uint64) key order
  (``key = iX + nX*iY + nX*nY*iZ``; i.e. z-major, then y, then x) instead of libstdc++ ``unordered_map``
  iteration order. L1 is built from the unchanged input, so it is bit-exact; but level ``i+1`` sums the points of
  level ``i`` in that level's order, so levels >= 2 can differ from the official ones by an ulp or so (the same
  floats summed in another order; 4.8e-7 m at most on the fixtures).
* Radius search is exact w.r.t. the float32 rule: support ``j`` is a neighbour of query ``q`` iff
  ``((dx*dx + dy*dy) + dz*dz) < r*r`` in float32 (``r`` cast to float32, strict), rows sorted by that float32
  value, **exact ties broken by increasing support index** (the official order of tied entries comes from the
  nanoflann traversal and is not reproduced), truncated to the nearest ``limit``. Only rows with an exact distance
  tie at the truncation cut (or in column 0) can therefore keep a different set / first column than the official.

Search library (measured on the 3DMatch demo pair, 2 vCPUs)
-----------------------------------------------------------
``open3d.core.nns.NearestNeighborSearch.hybrid_search`` (nanoflann inside, TBB-parallel, holds the GIL) is used when
Open3D is importable; ``scipy.spatial.cKDTree.query(k, distance_upper_bound, workers=-1)`` is the fallback
(``backend="scipy"``). Findings:

* Open3D hybrid search: strict ``<`` at the radius (a point at exactly ``r`` is excluded); returns the nearest
  ``max_knn`` sorted by distance (checked on all 2166 truncated level-0 ref rows against the full radius sets) and
  its float32 squared distances were bit-identical to ``((dx*dx + dy*dy) + dz*dz)``; ties come out in traversal
  order. 18977 level-0 ref queries, ``max_knn=39``: ~22-33 ms (+ ~5 ms index build).
* cKDTree ``query(k, distance_upper_bound)``: also strict ``<`` (but ``query_ball_point`` is inclusive ``<=``!);
  returns the ``k`` nearest sorted by float64 distance; ~55-60 ms for the same queries. Open3D is therefore the
  default.

Neither library is trusted for the float32 rule itself: the search runs with a radius inflated by a few ppm and
``limit + 1`` neighbours, the float32 squared distances are recomputed here and filtered/sorted, and every row whose
result could depend on points the library did not return (an exact or near tie at the cut, or a row the library
truncated before the radius) is searched again with a larger ``k`` until it is decided. The result is therefore the
same for both backends, bit for bit.

Performance: one library index per support cloud and level serves all three query sets that use it
(``neighbors[j]``, ``subsampling[j]`` and ``upsampling[j-1]`` share support, radius and limit), i.e. 8 searches per
pair; the float32 re-check is vectorised numpy, split over two threads for large query sets (when
``torch.get_num_threads() >= 2``). On the 3DMatch demo pair (2 vCPUs) ``build_pyramid`` takes ~0.21-0.25 s, about
60 % of it inside the library search.

The stages, one module each:

* ``validation``: the input checks shared by every stage (points, positive floats, integers, cloud sizes);
* ``grid``: barycentre grid subsampling (:func:`grid_subsample`);
* ``neighbors``: the stacked radius search (:func:`radius_neighbors`), its backends, helper thread and float32 re-check;
* ``build``: the stacked pyramid of one pair (:func:`build_pyramid`);
* ``calibration``: neighbour-limit calibration (:func:`calibrate_neighbor_limits`, :func:`neighbor_histogram_size`).
"""

from coff.data.pyramid.build import build_pyramid
from coff.data.pyramid.calibration import calibrate_neighbor_limits, neighbor_histogram_size
from coff.data.pyramid.grid import grid_subsample
from coff.data.pyramid.neighbors import radius_neighbors

__all__ = [
    "grid_subsample",
    "radius_neighbors",
    "build_pyramid",
    "calibrate_neighbor_limits",
    "neighbor_histogram_size",
]
