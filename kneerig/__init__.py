"""kneerig: cadaveric knee-testing pipeline (acquisition -> recordings -> reduction -> knee_model).

The distribution holds four top-level packages; this one only carries what every stage shares
(the exception hierarchy, the q/f conventions) and the ``kneerig`` console script.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("kneerig")
except _metadata.PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
