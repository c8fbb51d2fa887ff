"""mfdiag: model-free distributed control and fault diagnosis of multi-agent systems."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mfdiag")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = ["__version__", "diagnose"]

# after __version__: mfdiag.api imports only the lightest of the standard library at import
# time (pathlib, typing)
from mfdiag.api import diagnose
