"""Target files: circles of a known layout in the target's own frame (DESIGN.md, "Target file").

``{"circles": [{"id": 0, "center": [x, y, z], "radius": r, "normal": [..]}, ...]}``
(normal +z unless given) or ``{"grid": {"rows", "cols", "pitch", "radius",
"origin"}}`` (ids row by row, x along columns, y along rows). A grid with
``"asymmetric": true`` is OpenCV's asymmetric circles grid (``findCirclesGrid``'s
``CALIB_CB_ASYMMETRIC_GRID``, its ``acircles_pattern.png`` 4 x 11): ``cols``
dots a row ``pitch`` apart, rows ``pitch / 2`` apart, every odd row shifted by
``pitch / 2``; dot ``(i, j)`` at ``((2 j + i % 2) pitch / 2, i pitch / 2)``,
OpenCV's object points with ``pitch`` twice its ``squareSize``.

Other keys are refused (a misspelt ``"orgin"`` would move every circle
silently); keys that start with ``_`` are notes, and ignored. The same may be
written in YAML. HALCON's plate description files (``.descr``, `halcon_descr`)
are target files too.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from ._json import read_text, refuse_unknown_keys

__all__ = ["Target", "TargetError", "as_target", "grid_shape", "halcon_descr", "load_target", "target_from_dict"]


MAX_GRID = 10**6  # circles: beyond, a grid's arrays (and every search over them) outgrow a machine's memory


class TargetError(ValueError):
    pass


@dataclass(frozen=True, eq=False)
class Target:
    ids: np.ndarray  # (M,) int
    center: np.ndarray  # (M, 3), target frame
    normal: np.ndarray  # (M, 3), unit
    radius: np.ndarray  # (M,)

    def __len__(self):
        return len(self.ids)

    def to_dict(self) -> dict:
        """The target file's ``{"circles": [...]}`` form."""
        return {"circles": [{"id": int(i), "center": c.tolist(), "radius": float(r), "normal": n.tolist()}
                            for i, c, r, n in zip(self.ids, self.center, self.radius, self.normal)]}


def _vector(v, n, what):
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise TargetError(f"{what} must be numbers, got {v!r}") from None
    if a.shape != (n,) or not np.isfinite(a).all():
        raise TargetError(f"{what} must be {n} finite numbers, got {v!r}")
    return a


def _positive(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
        raise TargetError(f"{what} must be a number > 0, got {v!r}")
    return float(v)


def grid_shape(target: Target) -> tuple[int, int, bool]:
    """``(rows, cols, asymmetric)`` of a target whose circles lie as a grid file's do (`target_from_dict`), at
    any scale and origin; a `TargetError` where they do not."""
    def cells(a):  # each coordinate's place among the distinct values (rounded: a file's decimals need not add up)
        span = np.ptp(a)
        if span == 0:
            return np.zeros(len(a), int)
        levels = np.unique(np.round((a - a.min()) / span, 9))
        return np.rint((a - a.min()) / (span * np.median(np.diff(levels)))).astype(int)

    u, v = cells(target.center[:, 0]), cells(target.center[:, 1])
    rows, width = int(v.max()) + 1, int(u.max()) + 1
    distinct = len(set(zip(u.tolist(), v.tolist())))
    if rows * width == len(target) == distinct:
        return rows, width, False
    if width % 2 == 0 and 2 * len(target) == rows * width == 2 * distinct and np.all((u + v) % 2 == 0):
        return rows, width // 2, True  # one colour of a checkerboard: OpenCV's asymmetric grid
    raise TargetError("the target is no grid of rows x cols dots (nor OpenCV's asymmetric grid)")


def target_from_dict(d) -> Target:
    """A `Target` from a parsed target file (the module's two forms); a `TargetError` that names what is wrong."""
    if not isinstance(d, dict) or ("grid" in d) == ("circles" in d):
        raise TargetError("a target holds either 'grid' or 'circles'")
    refuse_unknown_keys(d, ("grid", "circles"), "", TargetError)
    if "grid" in d:
        g = d["grid"]
        if not isinstance(g, dict):
            raise TargetError("'grid' must be an object")
        refuse_unknown_keys(g, ("rows", "cols", "pitch", "radius", "origin", "asymmetric"), "grid: ", TargetError)
        for k in ("rows", "cols", "pitch", "radius"):
            if k not in g:
                raise TargetError(f"grid: missing key '{k}'")
        rows, cols = g["rows"], g["cols"]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (rows, cols)):
            raise TargetError("grid: 'rows' and 'cols' must be positive integers")
        if rows * cols > MAX_GRID:
            raise TargetError(f"grid: {rows} x {cols} circles is more than the {MAX_GRID:,} a grid may hold")
        pitch, radius = _positive(g["pitch"], "grid: 'pitch'"), _positive(g["radius"], "grid: 'radius'")
        asymmetric = g.get("asymmetric", False)
        if not isinstance(asymmetric, bool):
            raise TargetError(f"grid: 'asymmetric' must be true or false, got {asymmetric!r}")
        nearest = pitch / np.sqrt(2) if asymmetric else pitch
        if 2 * radius >= nearest:
            raise TargetError(f"grid: circles overlap (2 radius >= {'pitch / sqrt 2' if asymmetric else 'pitch'})")
        origin = _vector(g.get("origin", [0, 0, 0]), 3, "grid: 'origin'")
        r, c = np.divmod(np.arange(rows * cols), cols)
        x, y = ((2 * c + r % 2) * pitch / 2, r * pitch / 2) if asymmetric else (c * pitch, r * pitch)
        center = origin + np.stack([x, y, np.zeros(rows * cols)], axis=1)
        return Target(np.arange(rows * cols), center, np.tile([0.0, 0.0, 1.0], (rows * cols, 1)),
                      np.full(rows * cols, radius))
    circles = d["circles"]
    if not isinstance(circles, list) or not circles:
        raise TargetError("'circles' must be a non-empty list")
    ids, centers, normals, radii = [], [], [], []
    for k, c in enumerate(circles):
        if not isinstance(c, dict) or "center" not in c or "radius" not in c:
            raise TargetError(f"circle {k}: needs 'center' and 'radius'")
        refuse_unknown_keys(c, ("id", "center", "radius", "normal"), f"circle {k}: ", TargetError)
        i = c.get("id", k)
        if isinstance(i, bool) or not isinstance(i, (int, float)) or not math.isfinite(i) or i != int(i) or i < 0:
            # (A negative id is the matching's "no circle": circle -1 came out an outlier.)
            raise TargetError(f"circle {k}: 'id' must be an integer >= 0, got {i!r}")
        ids.append(int(i))
        centers.append(_vector(c["center"], 3, f"circle {k}: 'center'"))
        n = _vector(c.get("normal", [0, 0, 1]), 3, f"circle {k}: 'normal'")
        if np.linalg.norm(n) == 0:
            raise TargetError(f"circle {k}: 'normal' must not be zero")
        normals.append(n / np.linalg.norm(n))
        radii.append(_positive(c["radius"], f"circle {k}: 'radius'"))
    if len(set(ids)) != len(ids):
        raise TargetError("circle ids must be unique")
    return Target(np.array(ids), np.array(centers), np.array(normals), np.array(radii))


def halcon_descr(text: str) -> Target:
    """A `Target` from a HALCON calibration plate description (``gen_caltab``'s ``.descr``, "Plate Description
    Version 2"): its marks, lines of ``x y radius``, ids in the file's order (row by row from the top, x to the
    right, y down: the grid files' order), in the file's unit, metres. HALCON's plate frame has its +z into
    the plate, away from a camera that sees the marks: ``--handedness back``.

    The plate's other lines (``r``, ``c``: rows and columns, checked against the marks; ``o``, ``i``, ``t``,
    ``w``: its rim, frame and corner triangle) place no circle. A ``z`` offset other than 0 is refused rather
    than guessed at (give the marks' z in a target file's circles), and so is any line not of that form (a
    hexagonal plate's, whose file this is not)."""
    keys = {"r", "c", "o", "i", "t", "w", "z"}
    counts, marks = {}, []
    for n, line in enumerate(text.splitlines(), 1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        try:
            values = [float(w) for w in words[1:]] if words[0] in keys else [float(w) for w in words]
        except ValueError:
            values = None
        if values is None or not np.isfinite(values).all():
            raise TargetError(f"line {n}: {line.strip()!r} is not a plate description's line")
        key = words[0]
        if key in ("r", "c") and len(values) == 1 and values[0] == int(values[0]) and values[0] > 0:
            counts[key] = int(values[0])
        elif key == "z" and len(values) == 1:
            if values[0] != 0:
                raise TargetError(f"line {n}: the plate's z offset {values[0]:g} is not taken: give the marks' "
                                  "z in a target file's circles instead")
        elif (key in ("o", "i", "t") and len(values) == 4) or (key == "w" and len(values) == 1):
            pass  # (the rim, the frame and its triangle: no circles)
        elif key not in keys and len(values) == 3:
            if values[2] <= 0:
                raise TargetError(f"line {n}: a mark's radius must be > 0, got {words[2]}")
            marks.append(values)
        else:
            raise TargetError(f"line {n}: {line.strip()!r} is not a plate description's line")
    if not marks:
        raise TargetError("no calibration marks (lines of 'x y radius')")
    if len(counts) == 2 and counts["r"] * counts["c"] != len(marks):
        raise TargetError(f"{len(marks)} marks, but the plate has {counts['r']} rows x {counts['c']} columns")
    m = np.array(marks)
    return Target(np.arange(len(m)), np.column_stack([m[:, :2], np.zeros(len(m))]),
                  np.tile([0.0, 0.0, 1.0], (len(m), 1)), m[:, 2].copy())


def _parsed(text: str) -> dict:
    """A JSON or YAML target file's contents; robot_cal_tools' ``target.yaml`` refused with what it lacks."""
    import yaml

    try:
        d = json.loads(text) if text.lstrip().startswith("{") else yaml.safe_load(text)
    except Exception as e:  # json and yaml raise several unrelated types
        raise TargetError(f"not valid JSON or YAML: {str(e).splitlines()[0]}") from None
    if isinstance(d, dict) and "target_finder" in d:
        finder = d["target_finder"] if isinstance(d["target_finder"], dict) else {}
        rows, cols, spacing = (finder.get(k, "?") for k in ("rows", "cols", "spacing"))
        raise TargetError(f"a robot_cal_tools target ({rows} x {cols} dots {spacing} apart) gives no dot radius, "
                          "which the circle pose needs: write a target file, "
                          f'{{"grid": {{"rows": {rows}, "cols": {cols}, "pitch": {spacing}, "radius": R}}}} '
                          "(examples/rct-10x10-target.json is that of ../shared/data/rct-10x10)")
    return d


def load_target(path) -> Target:
    """Read a target file: JSON or YAML (`target_from_dict`), or HALCON's ``.descr`` (`halcon_descr`); a
    `TargetError` naming the file and what is wrong."""
    text = read_text(path, "target file", TargetError)
    try:
        if os.fspath(path).lower().endswith(".descr") or text.lstrip().startswith("# Plate Description"):
            return halcon_descr(text)
        return target_from_dict(_parsed(text))
    except TargetError as e:
        raise TargetError(f"target file {path}: {e}") from None


def as_target(target) -> Target:
    """A target from a `Target` (returned as it is), a target file's dict or its path; a `TargetError` for a
    bad file, a ``TypeError`` for anything else."""
    if isinstance(target, Target):
        return target
    if isinstance(target, dict):
        return target_from_dict(target)
    if isinstance(target, (str, os.PathLike)):
        return load_target(target)
    raise TypeError(f"target must be a Target, a target file's dict or its path, got {type(target).__name__}")
