"""Reading a JSON file (scene, target, sensor) with one clear error line for each way it can fail."""

from __future__ import annotations

import json
import os


def read_json(path, what: str, error: type[Exception]):
    """The parsed contents of ``path``; ``error`` (a ValueError subclass) saying which ``what`` file and why."""
    try:
        with open(os.fspath(path), encoding="utf-8") as fh:
            return json.load(fh)
    except OSError as e:
        raise error(f"cannot read {what} {path}: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{what} {path} is not valid JSON: {e}") from None
