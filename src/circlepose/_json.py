"""JSON: reading a file (scene, target, sensor) with one clear error line for each way it can fail, and
writing numbers that JSON can hold."""

from __future__ import annotations

import json
import math
import os


def finite_or_none(x):
    """``x`` as a float, or None where it is infinite or NaN (a singular fit's standard deviation): JSON has no
    infinity, and strict parsers refuse ``Infinity``."""
    return float(x) if math.isfinite(x) else None


def read_json(path, what: str, error: type[Exception]):
    """The parsed contents of ``path``; ``error`` (a ValueError subclass) saying which ``what`` file and why."""
    try:
        with open(os.fspath(path), encoding="utf-8") as fh:
            return json.load(fh)
    except OSError as e:
        raise error(f"cannot read {what} {path}: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{what} {path} is not valid JSON: {e}") from None
