"""The proxy's request log: one JSON object per line, appended, thread-safe."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any


class JsonlLog:
    """Appends one JSON object per line, thread-safe, flushed per line (a crash loses nothing written)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = path.open("a", encoding="utf-8")

    def write(self, entry: dict[str, Any]) -> None:
        if self._file is None:
            return
        line = json.dumps(entry, default=str, ensure_ascii=False)
        with self._lock:
            self._file.write(line + "\n")
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
