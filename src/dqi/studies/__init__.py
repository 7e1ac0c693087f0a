"""The paper's studies as commands: `dqi artifacts`, `dqi stats`, `dqi show`, `dqi validate`.

Each writes its tables (CSV), its plots (PNG) and a `study.json` (the study's name, settings and a
one-line summary) into its output folder; `dqi report` finds them there.
"""

from __future__ import annotations

import json
from pathlib import Path

from dqi._util.files import write_atomic
from dqi.quality.labels import read_labels

__all__ = ["read_labels", "write_study_json", "split_names"]


def split_names(text: str | None) -> list[str]:
    """`"fog, darken"` -> `["fog", "darken"]`; empty or None gives []."""
    return [part.strip() for part in (text or "").split(",") if part.strip()]


def write_study_json(out: Path, study: str, settings: dict, summary: str = "") -> Path:
    """Write `out/study.json`: what `dqi report` shows as the study's settings and summary.

    A study's "done" marker (`dqi demo` skips a study that has it): written last, and whole.
    """
    from dqi.version import DQI_DEFINITION_VERSION, __version__

    data = {"study": study, "summary": summary, "dqi": __version__,
            "dqi_definition": DQI_DEFINITION_VERSION, "settings": settings}
    path = out / "study.json"
    write_atomic(path, json.dumps(data, indent=2, default=str))
    return path
