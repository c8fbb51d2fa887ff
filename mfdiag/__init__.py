"""mfdiag: model-free distributed control and fault diagnosis of multi-agent systems."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mfdiag")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = ["__version__", "diagnose"]


def __getattr__(name: str) -> object:
    # mfdiag.diagnose without importing pandas and the engine at `import mfdiag`
    if name == "diagnose":
        from mfdiag.api import diagnose

        return diagnose
    raise AttributeError(f"module 'mfdiag' has no attribute {name!r}")
