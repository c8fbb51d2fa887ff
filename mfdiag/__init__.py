"""mfdiag: model-free distributed control and fault diagnosis of multi-agent systems."""

from __future__ import annotations

from typing import Any

__all__ = ["__version__", "diagnose"]


def __getattr__(name: str) -> Any:
    """``__version__`` (the installed package's metadata) and :func:`mfdiag.api.diagnose`,
    loaded at their first use: importing importlib.metadata and mfdiag.api takes about
    50 ms, which the ``mfdiag`` command would spend before it sets what a stop does
    (``mfdiag.__main__``)."""
    if name == "diagnose":
        from mfdiag.api import diagnose

        return diagnose
    if name != "__version__":
        raise AttributeError(f"module 'mfdiag' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        found = version("mfdiag")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        found = "0.0.0"
    globals()["__version__"] = found
    return found
