"""Child processes die with their parent.

A worker (the replay's background writer, a pool worker of ``datasets generate`` or of
``tune``) asks the kernel to kill it when its parent dies, even by ``kill -9`` (Linux
``prctl(PR_SET_PDEATHSIG)``); elsewhere this does nothing and the documented behaviour is
what the platform's pools do.
"""

from __future__ import annotations

import os
import signal

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Make this process be killed when its parent dies (Linux); a no-op elsewhere."""
    import ctypes

    parent = os.getppid()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request: follow it now
        os._exit(1)
