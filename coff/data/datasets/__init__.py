"""Dataset plugins (registry kind ``dataset``): each yields ``coff.containers.PairItem``.

``threedmatch`` (3DMatch, 3DLoMatch, ``*_planar``), ``indoorlrs``, ``scannetpp`` read OFF's layouts
(SPEC 2.1-2.3); ``folder`` reads a user's own fragments and pairs file (docs/datasets.md).
"""

from coff.data.datasets.folder import FolderDataset
from coff.data.datasets.indoorlrs import IndoorLRSDataset
from coff.data.datasets.scannetpp import ScanNetppDataset
from coff.data.datasets.threedmatch import BenchmarkPairDataset, ThreeDMatchDataset

__all__ = ["BenchmarkPairDataset", "FolderDataset", "IndoorLRSDataset", "ScanNetppDataset", "ThreeDMatchDataset"]
