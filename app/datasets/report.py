"""What an import wrote (``ImportReport``) and the provenance digest of its source, shared by
``gvio import`` (``app/importer.py``) and the dataset converters in this package."""

from __future__ import annotations

import hashlib
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


def file_digest(path: Path) -> str:
    """sha256 of a file or of a directory's files (names and contents), for provenance."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


@dataclass
class ImportReport:
    """What an import wrote and what it had to guess or skip."""

    source: Path
    out: Path
    written: Counter = field(default_factory=Counter)  # output topic -> messages
    skipped: Counter = field(default_factory=Counter)  # reason -> count
    warnings: list[str] = field(default_factory=list)
    figures: dict[str, float] = field(default_factory=dict)

    def warn(self, text: str) -> None:
        self.warnings.append(text)  # printed with the report
        log.debug("%s", text)

    def text(self) -> str:
        lines = [f"wrote {self.out} from {self.source}"]
        for t, n in sorted(self.written.items()):
            lines.append(f"  {t}: {n} messages")
        for r, n in sorted(self.skipped.items()):
            lines.append(f"  skipped {n} x {r}")
        for k, v in self.figures.items():
            lines.append(f"  {k}: {v:.6g}")
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        return "\n".join(lines)
