"""JSON: reading a file (scene, target, sensor) with one clear error line for each way it can fail, refusing
the keys it has not got, and writing numbers that JSON can hold."""

from __future__ import annotations

import difflib
import json
import math
import os


def finite_or_none(x):
    """``x`` as a float, or None where it is infinite or NaN (a singular fit's standard deviation): JSON has no
    infinity, and strict parsers refuse ``Infinity``."""
    return float(x) if math.isfinite(x) else None


def read_text(path, what: str, error: type[Exception]) -> str:
    """The text of ``path`` (UTF-8); ``error`` (a ValueError subclass) saying which ``what`` file and why not."""
    try:
        with open(os.fspath(path), encoding="utf-8") as fh:
            return fh.read()
    except OSError as e:
        raise error(f"cannot read {what} {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise error(f"{what} {path} is not text") from None


def read_json(path, what: str, error: type[Exception]):
    """The parsed contents of ``path``; ``error`` (a ValueError subclass) saying which ``what`` file and why."""
    text = read_text(path, what, error)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{what} {path} is not valid JSON: {e}") from None


def refuse_unknown_keys(d: dict, keys, where: str, error: type[Exception]):
    """``error`` for a key of ``d`` that is not one of ``keys``, naming the likely one (a misspelt key would
    be ignored, and its default taken silently); keys that start with ``_`` are notes."""
    for key in d:
        if key not in keys and not str(key).startswith("_"):
            near = [k for k in keys if k.lower() == str(key).lower()] or difflib.get_close_matches(str(key), keys, 1)
            raise error(f"{where}unknown key {key!r}" + (f" (did you mean {near[0]!r}?)" if near else "") +
                        "; keys starting with '_' are notes")
