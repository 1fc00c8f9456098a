"""The one exception hierarchy of mrslam.

Every error caused by user input (a file, a flag, a config value) is a
subclass of :class:`MrslamError`; the CLI prints ``str(err)`` as one line and
exits with code 2. Messages name the offending file or item and say what is
wrong with it.

The libraries ``place_recognition`` and ``backend`` never import ``mrslam``
(see docs/ARCHITECTURE.md); they raise their own ``ValueError`` subclasses, which the CLI
treats the same way (see :data:`USER_ERRORS`).
"""

from __future__ import annotations


class MrslamError(Exception):
    """Base of every mrslam error that is the user's to fix."""


class ConfigError(MrslamError):
    """A configuration file or override is invalid."""


class DatasetError(MrslamError):
    """A dataset on disk is missing, malformed or inconsistent."""


class TrajectoryError(DatasetError):
    """A trajectory file (KITTI or TUM) is malformed."""


class CalibrationError(DatasetError):
    """A calibration file is missing or malformed."""


class SplitError(MrslamError):
    """A split or trial request cannot be satisfied."""


class FleetError(MrslamError):
    """A fleet cannot be started or run (a robot failed to come up, a port is taken, ...)."""


def _library_errors() -> tuple[type[BaseException], ...]:
    errs: list[type[BaseException]] = [MrslamError]
    try:  # the libraries are optional at import time of this module
        from place_recognition.errors import PlaceRecognitionError

        errs.append(PlaceRecognitionError)
    except ImportError:  # pragma: no cover - library not built yet
        pass
    try:
        from backend.errors import BackendError

        errs.append(BackendError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


USER_ERRORS: tuple[type[BaseException], ...] = _library_errors()
