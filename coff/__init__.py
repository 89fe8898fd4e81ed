"""coff: cross-modal feature fusion for point cloud registration, as a plugin framework."""


def _provide_libusb() -> None:
    """open3d's Linux wheels link libusb-1.0 (for RealSense cameras), which minimal systems lack; load
    the copy of the ``libusb-package`` wheel under its soname first, so that ``import open3d`` works."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libusb-1.0.so.0")
    except OSError:
        try:
            import libusb_package
        except ImportError:
            return
        path = libusb_package.get_library_path()
        if path is not None:
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_provide_libusb()

from coff.containers import Correspondences, PointPyramid, RegistrationResult, TransformEstimate  # noqa: E402

__version__ = "0.1.0"

__all__ = ["Correspondences", "PointPyramid", "RegistrationResult", "TransformEstimate", "register", "__version__"]


def register(*args, **kwargs):
    """Register SRC onto REF; see :func:`coff.api.register`."""
    from coff.api import register as _register

    return _register(*args, **kwargs)
