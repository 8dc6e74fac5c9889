"""Reading the small JSON files that datasets and runs carry (cameras, labels, transforms), with errors that name
the file and what it should have been."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json_file(path: str | Path, what: str) -> Any:
    """The parsed contents of ``path``; ``what`` names the file in the errors: FileNotFoundError when there is no
    such file, ValueError when it is not UTF-8 JSON."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found ({what})")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path} is not valid JSON ({what}): {error}") from error
