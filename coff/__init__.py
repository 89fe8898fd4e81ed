"""coff: cross-modal feature fusion for point cloud registration, as a plugin framework."""

from coff.containers import Correspondences, PointPyramid, RegistrationResult, TransformEstimate

__version__ = "0.1.0"

__all__ = ["Correspondences", "PointPyramid", "RegistrationResult", "TransformEstimate", "register", "__version__"]


def register(*args, **kwargs):
    """Register SRC onto REF; see :func:`coff.api.register`."""
    from coff.api import register as _register

    return _register(*args, **kwargs)
