"""The plugin pcstream installs on the workers of the LocalCluster it starts (imports distributed)."""
from __future__ import annotations

import signal
import threading
from typing import Any

from distributed import WorkerPlugin

__all__ = ["IgnoreCtrlC"]


class IgnoreCtrlC(WorkerPlugin):
    """The worker process ignores SIGINT: the client that started it handles Ctrl-C and stops
    it (see ``pcstream.engine.schedule``), so it prints no traceback of its own."""

    name = "pcstream-ignore-ctrl-c"

    def setup(self, worker: Any) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
