"""Camera files: DESIGN.md's JSON (read and write), OpenCV FileStorage, ROS camera_info and HALCON (read).

- circlepose JSON: ``{"model": "tsai", "f": ..., "kappa1": ..., ...}`` or
  ``{"model": "opencv", "K": 3x3, "dist": [k1, k2, p1, p2, k3], ...}`` (``dist``
  may also have OpenCV's 8, 12 or 14 terms: rational, thin prism, tilt), with
  optional ``R``, ``T`` (absent: the world frame is the camera frame; ``R``
  may be a rotation vector, OpenCV's ``rvec``, as ``cv2.Rodrigues`` takes it) and
  ``gamma``, the images' tone curve (light = top (stored / top)^gamma;
  absent: 1, linear images).
- OpenCV FileStorage, YAML (``%YAML:1.0``, ``!!opencv-matrix``), XML or JSON,
  as written by ``cv::FileStorage`` after ``calibrateCamera`` (OpenCV's
  calibration sample's ``out_camera_data.xml`` too): ``camera_matrix`` and
  ``distortion_coefficients`` (also ``image_width``, ``image_height``); OpenCV's
  interactive calibration app's ``cameraMatrix``, ``dist_coeffs`` and
  ``cameraResolution``.
- ROS ``camera_info`` YAML (``camera_calibration``'s output): ``camera_matrix``
  and ``distortion_coefficients`` as ``{rows, cols, data}``, ``image_width``,
  ``image_height``, ``distortion_model: plumb_bob`` or ``rational_polynomial``.

- HALCON's camera parameter file (``write_cam_par``'s ``.dat``) of an
  area-scan camera with the division model (`camera.DivisionCamera`: Focus,
  Kappa, Sx, Sy, Cx, Cy, ImageWidth, ImageHeight); the same as circlepose
  JSON: ``{"model": "halcon_division", "Focus": ..., "Kappa": ..., ...}``.
  HALCON's other models (polynomial, telecentric, tilt, line scan) are refused by name.

Every problem is a `CameraFileError` (a ``ValueError``) naming the file and
the key. No distortion terms at all (ROS's ``D: []``) is a camera without
distortion, as OpenCV takes an empty ``distCoeffs``.
"""

from __future__ import annotations

import difflib
import json
import os
import re

import numpy as np

from ._json import read_text
from .camera import CAMERAS, CameraError, DivisionCamera, OpenCVCamera, TsaiCamera

__all__ = ["CameraFileError", "as_camera", "camera_from_dict", "load_camera", "save_camera"]

_TSAI_KEYS = ("f", "kappa1", "sx", "Cx", "Cy", "dx", "dy", "Ncx", "Nfx")
_DIVISION_KEYS = ("Focus", "Kappa", "Sx", "Sy", "Cx", "Cy")


class CameraFileError(ValueError):
    pass


def _matrix(value, shape, key):
    """A matrix from a nested list, a flat list, or an OpenCV/ROS ``{rows, cols, data}`` mapping."""
    if isinstance(value, dict):
        if "data" not in value:
            raise CameraFileError(f"'{key}' has no 'data'")
        value = value["data"]
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CameraFileError(f"'{key}' must be numbers, got {value!r}") from None
    n = int(np.prod(shape))
    if a.size != n:
        raise CameraFileError(f"'{key}' must have {n} numbers (shape {shape}), got {a.size}")
    if not np.isfinite(a).all():
        raise CameraFileError(f"'{key}' has non-finite numbers")
    return a.reshape(shape)


def _pose(d):
    if "R" in d and np.size(d["R"]) == 3:  # a rotation vector (rvec)
        from scipy.spatial.transform import Rotation

        R = Rotation.from_rotvec(_matrix(d["R"], (3,), "R")).as_matrix()
    else:
        R = _matrix(d["R"], (3, 3), "R") if "R" in d else np.eye(3)
    T = _matrix(d["T"], (3,), "T") if "T" in d else np.zeros(3)
    return R, T


def _size(d, default=None):
    res = d.get("cameraResolution")  # (OpenCV's interactive calibration app: a cv::Size, [width, height])
    if isinstance(res, dict) and "data" in res:  # (written as a matrix)
        res = res["data"]
    if isinstance(res, (list, tuple)) and len(res) == 2 and "width" not in d:
        d = {**d, **{k: _number_or_text(x) if isinstance(x, str) else x for k, x in zip(("width", "height"), res)}}
    out = []
    for key in ("width", "height"):
        v = d.get(key, d.get(f"image_{key}", default))
        if v is None:
            raise CameraFileError(f"missing key '{key}' (or 'image_{key}'): the images' size in pixels")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v <= 0:
            raise CameraFileError(f"'{key}' must be a positive integer, got {v!r}")
        out.append(int(v))
    return out


def _refuse_slips(d, keys):
    """A file's other keys are allowed (a calibration's figures, OpenCV's and ROS's own), but an optional key in
    other letters, or gamma misspelt, is a slip: a "t" for "T" put the camera at the world's origin."""
    keys = (*keys, "R", "T", "gamma", "width", "height")
    for k in d:
        like = [known for known in keys if known not in d and (str(k).lower() == known.lower() or (
            known == "gamma" and difflib.get_close_matches(str(k).lower(), [known], 1, 0.75)))]
        if like:
            raise CameraFileError(f"key {k!r} should be {like[0]!r}")


def camera_from_dict(d: dict):
    """A `TsaiCamera` or `OpenCVCamera` from a parsed camera file (any supported layout)."""
    if not isinstance(d, dict):
        raise CameraFileError("a camera file must hold a JSON/YAML mapping")
    try:
        model = d.get("model")
        model = model.lower() if isinstance(model, str) else model  # ("OpenCV", as its docs spell it)
        if model is None and ("camera_matrix" in d or "cameraMatrix" in d):
            model = "opencv"
        keys = {"tsai": _TSAI_KEYS, "halcon_division": _DIVISION_KEYS, "opencv": ("K", "dist")}.get(model)
        if keys:
            _refuse_slips(d, keys)
        if model in ("tsai", "halcon_division"):
            missing = [k for k in keys if k not in d]
            if missing:
                raise CameraFileError(f"missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}")
            vals = {}
            for k in keys:
                v = d[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise CameraFileError(f"'{k}' must be a number, got {v!r}")
                vals[k] = float(v)
            width, height = _size(d)
            R, T = _pose(d)
            return (TsaiCamera if model == "tsai" else DivisionCamera)(width=width, height=height, R=R, T=T,
                                                                        gamma=d.get("gamma", 1.0), **vals)
        if model == "opencv":
            # (Ours; OpenCV's calibration sample's and ROS's; OpenCV's interactive calibration app's.)
            Kkey = next((k for k in ("K", "camera_matrix", "cameraMatrix") if k in d), "K")
            Dkey = next((k for k in ("dist", "distortion_coefficients", "dist_coeffs") if k in d), "dist")
            if Kkey not in d:
                raise CameraFileError("missing key 'K' (or 'camera_matrix', 'cameraMatrix')")
            if Dkey not in d:
                raise CameraFileError("missing key 'dist' (or 'distortion_coefficients', 'dist_coeffs')")
            dm = d.get("distortion_model", "plumb_bob")
            if dm not in ("plumb_bob", "rational_polynomial") and Kkey != "K":
                raise CameraFileError(f"distortion_model {dm!r} is not supported (plumb_bob and "
                                      "rational_polynomial are)")
            K = _matrix(d[Kkey], (3, 3), Kkey)
            dist = np.asarray(d[Dkey]["data"] if isinstance(d[Dkey], dict) else d[Dkey], dtype=float).ravel()
            if dist.size == 0:
                dist = np.zeros(5)
            if dist.size not in (4, 5, 8, 12, 14):
                raise CameraFileError(f"'{Dkey}' has {dist.size} terms; OpenCV's models have 4, 5, 8, 12 or 14 "
                                      "(k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y)")
            width, height = _size(d)
            R, T = _pose(d)
            return OpenCVCamera(width=width, height=height, K=K, dist=dist, R=R, T=T, gamma=d.get("gamma", 1.0))
    except CameraError as e:
        raise CameraFileError(str(e)) from None
    except (TypeError, ValueError) as e:
        if isinstance(e, CameraFileError):
            raise
        raise CameraFileError(str(e)) from None
    raise CameraFileError(f"unknown camera model {d.get('model')!r} (expected 'tsai', 'opencv' or 'halcon_division', "
                          "or an OpenCV/ROS file with 'camera_matrix' or 'cameraMatrix')")


_HALCON_NAMES = {**{k: k for k in _DIVISION_KEYS}, "ImageWidth": "width", "ImageHeight": "height"}  # -> our keys
_HALCON_OTHER_MODELS = {"Poly1": "the polynomial model (area_scan_polynomial)",
                        "Magnification": "a telecentric lens", "Tilt": "a tilt lens", "Rot": "a tilt lens",
                        "ImagePlaneDist": "a tilt lens", "Vx": "a line-scan camera"}


def _halcon_dat(text: str) -> dict:
    """HALCON's camera parameter file (``write_cam_par``: ``Name:short: value;`` lines, each followed by its
    type and its description) of the division model as our dict. Other models are refused by name: they
    need camera models of their own."""
    d = {"model": "halcon_division"}
    for n, line in enumerate(text.splitlines(), 1):
        m = re.match(r"\s*([A-Za-z]\w*):([a-z]\w*):\s*([^;]*);", line)
        if m is None or line.lstrip().startswith("ParGroup:"):
            continue  # (comments, the parameter group, each parameter's type line and its quoted description)
        name, value = m.group(1), m.group(3).strip().strip('"')
        if name in ("Type", "CameraType"):
            if value != "area_scan_division":
                raise CameraFileError(f"line {n}: HALCON camera type {value!r} is not read (area_scan_division is)")
            continue
        if name in _HALCON_OTHER_MODELS:
            raise CameraFileError(f"line {n}: {name} is HALCON's parameter of {_HALCON_OTHER_MODELS[name]}, "
                                  "which is not read (the division model, with Kappa, is)")
        if name not in _HALCON_NAMES:
            raise CameraFileError(f"line {n}: unknown HALCON camera parameter {name!r}")
        try:
            d[_HALCON_NAMES[name]] = int(value) if name.startswith("Image") else float(value)
        except ValueError:
            raise CameraFileError(f"line {n}: {name} must be a number, got {value!r}") from None
    missing = [k for k, v in _HALCON_NAMES.items() if v not in d]
    if missing:
        raise CameraFileError(f"missing HALCON camera parameter{'s' if len(missing) > 1 else ''} "
                              f"{', '.join(missing)}")
    if d["Focus"] == 0:  # (HALCON's older files say a telecentric lens so)
        raise CameraFileError("Focus 0 is HALCON's telecentric lens, which is not read (a focal length > 0 is)")
    return d


def _is_halcon(text: str) -> bool:
    return text.lstrip().startswith("# INTERNAL CAMERA PARAMETERS") or "ParGroup:" in text


def _opencv_yaml(text: str):
    """Parse OpenCV FileStorage YAML: drop the ``%YAML:1.0`` line, accept ``!!opencv-matrix``."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def matrix(loader, node):
        return loader.construct_mapping(node, deep=True)

    Loader.add_constructor("tag:yaml.org,2002:opencv-matrix", matrix)
    Loader.add_constructor("!opencv-matrix", matrix)
    lines = [ln for ln in text.splitlines() if not ln.startswith("%YAML")]
    return yaml.load("\n".join(lines), Loader=Loader)


def _number_or_text(text):
    try:
        return int(text)
    except ValueError:
        try:
            return float(text)
        except ValueError:
            return text


def _opencv_xml(text: str):
    """Parse OpenCV FileStorage XML: ``<opencv_storage>``'s top-level nodes, a matrix (``type_id="opencv-matrix"``)
    as ``{rows, cols, data}``, any other node's text as a number where it is one."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(text)
    if root.tag != "opencv_storage":
        raise ValueError(f"the root element is <{root.tag}>, not <opencv_storage>")

    def value(node):
        if node.get("type_id") == "opencv-matrix":
            return {k: (node.findtext(k) or "").split() for k in ("rows", "cols", "data")}
        text = (node.text or "").strip()
        words = [_number_or_text(w) for w in text.split()]
        if len(words) > 1 and all(not isinstance(w, str) for w in words):
            return words  # (a cv::Size or a short vector: "640 480")
        return _number_or_text(text)

    return {node.tag: value(node) for node in root}


def load_camera(path):
    """Read a camera file (JSON, YAML or OpenCV's XML, HALCON's .dat, any supported layout)."""
    path = os.fspath(path)
    text = read_text(path, "camera file", CameraFileError)
    try:
        if _is_halcon(text):
            d = _halcon_dat(text)
        elif text.lstrip().startswith("{"):
            d = json.loads(text)
            d = d.get("opencv_storage", d) if isinstance(d, dict) else d
        elif text.lstrip().startswith("<"):
            d = _opencv_xml(text)
        else:
            d = _opencv_yaml(text)
    except CameraFileError as e:
        raise CameraFileError(f"camera file {path}: {e}") from None
    except Exception as e:  # json and yaml raise several unrelated types
        raise CameraFileError(f"camera file {path} is not valid JSON, YAML or XML: {str(e).splitlines()[0]}") from None
    try:
        return camera_from_dict(d)
    except CameraFileError as e:
        raise CameraFileError(f"camera file {path}: {e}") from None


def as_camera(camera):
    """A camera from a camera (returned as it is), a parsed camera file (a dict) or a camera file's path;
    a `CameraFileError` for a bad file, a ``TypeError`` for anything else."""
    if isinstance(camera, CAMERAS):
        return camera
    if isinstance(camera, dict):
        return camera_from_dict(camera)
    if isinstance(camera, (str, os.PathLike)):
        return load_camera(camera)
    raise TypeError("camera must be a TsaiCamera, OpenCVCamera or DivisionCamera, a camera file's dict or its path, "
                    f"got {type(camera).__name__}")


def save_camera(camera, path, **extra) -> None:
    """Write DESIGN.md's JSON, with any `extra` keys (e.g. ``rms_px``) added."""
    with open(os.fspath(path), "w", encoding="utf-8") as fh:
        json.dump({**camera.to_dict(), **extra}, fh, indent=2)
        fh.write("\n")
