"""Files written whole or not at all: the text goes to a temporary file beside the target, which then replaces it
(``os.replace``), so an interruption leaves the old file or none, never half of one."""
from __future__ import annotations

import os
from pathlib import Path


def write_text(path: str | Path, text: str) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)          # left only when the write failed
    return path
