"""What every ``kerb`` command prints with ``--json``: one JSON object on stdout."""

from __future__ import annotations

import json
import numbers
from typing import Any


def _fallback(obj: Any) -> Any:
    """numpy and other numbers as floats, anything else (paths, ...) as its text."""
    return float(obj) if isinstance(obj, numbers.Real) else str(obj)


def print_json(obj: object) -> None:
    """Print ``obj`` as indented JSON."""
    print(json.dumps(obj, indent=2, default=_fallback))
