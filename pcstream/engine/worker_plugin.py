"""The plugin pcstream installs on the workers of the LocalCluster it starts (imports distributed)."""
from __future__ import annotations

import logging
import signal
import sys
import threading
from typing import Any

from distributed import WorkerPlugin

__all__ = ["WorkerSetup"]


class WorkerSetup(WorkerPlugin):
    """The worker process ignores SIGINT: the client that started it handles Ctrl-C and stops
    it (see ``pcstream.engine.schedule``), so it prints no traceback of its own. Its stages'
    warnings reach the terminal as the client's do (``pcstream: ...``)."""

    name = "pcstream-worker-setup"

    def setup(self, worker: Any) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        log = logging.getLogger("pcstream")
        if not log.handlers:
            console = logging.StreamHandler(sys.stderr)
            console.setFormatter(logging.Formatter("pcstream: %(message)s"))
            log.addHandler(console)
            log.setLevel(logging.WARNING)
            log.propagate = False
