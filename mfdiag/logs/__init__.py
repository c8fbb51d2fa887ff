"""Agent I/O logs: the MCAP and Parquet writer, and streaming readers for MCAP, Parquet, CSV.

The one package that imports ``mcap`` and ``pyarrow`` for logs; it sits below both
``mfdiag.datasets`` (which writes logs) and ``mfdiag.replay`` (which reads them). Layouts,
the mapping file and the error classes are documented in docs/files.md.

Readers yield :class:`LogStep` objects, one time step of every agent, in log-time order,
holding at most one chunk (MCAP) or one record batch (Parquet, CSV) in memory. A reader
that meets damage raises :class:`LogError` *after* yielding every step before it, so the
caller can finish its outputs for the part of the log that was sound.
"""

from mfdiag.logs.mapping import Mapping, TimeUnit, default_topology
from mfdiag.logs.records import TOPIC_IO, TOPIC_TRUTH, LogError, LogStep, Source
from mfdiag.logs.source import open_log
from mfdiag.logs.writer import LogMeta, LogWriter, Row, RunStep

__all__ = [
    "TOPIC_IO",
    "TOPIC_TRUTH",
    "LogError",
    "LogMeta",
    "LogStep",
    "LogWriter",
    "Mapping",
    "Row",
    "RunStep",
    "Source",
    "TimeUnit",
    "default_topology",
    "open_log",
]
