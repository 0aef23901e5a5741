"""Names of files and folders made from labels and data specs."""

from __future__ import annotations

import re


def file_part(text: str) -> str:
    """``text`` as a part of a file or folder name: every run of other characters than letters, digits and
    ``_+.-`` one ``_``, none at the ends (``"keep 100%"`` -> ``keep_100``)."""
    return re.sub(r"[^A-Za-z0-9_+.-]+", "_", text).strip("_")
