"""Renderer: synthetic images of circle targets and spheres with exact ground truth.

The test bed of the image stage. A pixel's value is the area of it that each
shape covers, computed through the camera's full model (distortion
included): every sample point is back-projected (`pixel_to_image`) to a ray
and the ray is tested against the 3-D circle (inside its disc) or sphere (it
hits it). Pixels whose corners and neighbours all agree are whole; the rest,
those the boundary crosses, are supersampled ``S x S`` (default 16). The
optics' Gaussian blur acts on the light before the pixels integrate it: the
coverage is formed on a grid ``psf_oversample`` (default 4) times finer,
blurred there and averaged into pixels. Then Gaussian and Poisson noise, and
quantisation to 8 or 16 bits.

Scene (JSON or dict)::

    {"camera": {...camera file...} | "cam.json",
     "target": {"grid": {...}} | {"circles": [...]} | "target.json",   # DESIGN.md target file
     "target_pose": {"R": 3x3, "T": [3]},   # X_world = R X_target + T (default identity)
     "spheres": [{"center": [x, y, z], "radius": r}],                  # world frame
     "polarity": "dark" | "bright",        # dark dots on light (default), or back-lit holes
     "background": 200, "foreground": 20,  # grey levels (defaults from polarity)
     "blur_px": 0.7, "noise": 1.0, "poisson_gain": null, "bit_depth": 8,
     "gamma": 1.0,                         # stored = top (light / top)^(1 / gamma) (default: the camera's)
     "supersample": 16, "psf_oversample": 4, "seed": 0}

Paths in a scene file are taken from the scene file's folder. From Python,
``camera`` and ``target`` may also be the objects themselves
(`camera.OpenCVCamera`, `target.Target`).

A target's circles nested in one another (on one plane: a washer's two
edges, a ring marker's bands) alternate between the foreground and the
background, each ring's coverage exact; circles side by side are each the
foreground.

Levels, noise and blur are the light's; ``gamma`` encodes the noisy light
last, before quantisation, as a camera's tone curve does. Levels beyond the
bit depth are clipped, as a camera saturates; the truth's ``clipped_pixels``
counts them.

Other keys are refused (a misspelt one would be ignored); keys that start with
``_`` are notes, and ignored.

Ground truth: per circle its id, centre and normal (facing the camera) in
camera and world frames, radius, ``conic_image`` (exact, on the image plane
``z = focal``) and ``conic_px`` (the distortion-free camera's pixel conic,
``H_px_from_image`` applied: the ellipse that undistorted edge points lie
on); per sphere its centre and ``conic_image``; ``not_in_view``, the ids
of the circles and spheres (their index) that the image does not show.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
from scipy.ndimage import gaussian_filter

from ._json import read_json, refuse_unknown_keys
from .camera import CAMERAS, CameraError, check_rotation
from .camera_file import CameraFileError, camera_from_dict, load_camera
from .conics import conic_to_ellipse, transform_conic
from .forward import circle_conic, circle_rim, sphere_conic
from .target import Target, TargetError, load_target, target_from_dict

__all__ = ["SceneError", "render", "simulate"]


class SceneError(ValueError):
    pass


def _rays(camera, uv):
    xy = camera.pixel_to_image(uv)
    return np.concatenate([xy, np.full(xy.shape[:-1] + (1,), camera.focal)], axis=-1)


def _inside_circle(rays, center, normal, radius):
    denom = rays @ normal
    t = (center @ normal) / np.where(denom != 0, denom, np.nan)
    P = rays * t[..., None]
    with np.errstate(invalid="ignore"):
        return (t > 0) & (np.sum((P - center) ** 2, axis=-1) <= radius * radius)


def _inside_sphere(rays, center, radius):
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    along = d @ center
    with np.errstate(invalid="ignore"):
        return (along > 0) & (center @ center - along * along <= radius * radius)


SAMPLES_AT_ONCE = 2**20  # sub-pixel samples tested in one batch (about 100 MB of rays)


def _coverage(camera, inside, boundary_cam, S, shape, k=1):
    """Area coverage of one shape on a grid ``k`` times finer than the pixels (shape is the fine grid's).

    Returns ``(slices, block)``, the shape's box on the fine grid and its
    coverage there, or None when it is not in view.

    Fine cell ``(i, j)`` has its centre at pixel ``((j + 0.5)/k - 0.5, (i + 0.5)/k - 0.5)``;
    only the shape's bounding box is evaluated.
    """
    H, W = shape

    def to_px(f):  # fine-grid coordinates -> pixel coordinates
        return (f + 0.5) / k - 0.5

    front = boundary_cam[:, 2] > 0
    if not front.any():
        return None
    with np.errstate(invalid="ignore"):
        uv = camera.image_to_pixel(camera.focal * boundary_cam[front, :2] / boundary_cam[front, 2:])
    uv = uv[np.isfinite(uv).all(axis=1)]
    if not len(uv):
        return None
    fuv = (uv + 0.5) * k - 0.5
    u0, v0 = np.maximum(np.floor(fuv.min(axis=0)).astype(int) - 3 * k, 0)
    u1, v1 = np.minimum(np.ceil(fuv.max(axis=0)).astype(int) + 3 * k, [W - 1, H - 1])
    if u0 > u1 or v0 > v1:
        return None
    # Inside test at cell corners (cell centres are integers, corners at +-0.5).
    cu, cv = np.meshgrid(to_px(np.arange(u0, u1 + 2) - 0.5), to_px(np.arange(v0, v1 + 2) - 0.5))
    corner = inside(_rays(camera, np.stack([cu, cv], axis=-1)))
    n_in = corner[:-1, :-1].astype(int) + corner[1:, :-1] + corner[:-1, 1:] + corner[1:, 1:]
    mixed = (n_in > 0) & (n_in < 4)
    # A boundary can cross a cell between two corners of the same side: take the neighbours too.
    grown = mixed.copy()
    grown[1:] |= mixed[:-1]
    grown[:-1] |= mixed[1:]
    grown[:, 1:] |= mixed[:, :-1]
    grown[:, :-1] |= mixed[:, 1:]
    block = (n_in == 4).astype(float)
    rows, cols = np.nonzero(grown)
    offs = (np.arange(S) + 0.5) / S - 0.5
    ou, ov = (o.ravel()[None, :] for o in np.meshgrid(offs, offs))
    step = max(1, SAMPLES_AT_ONCE // (S * S))  # (all at once, a supersample of 1000 took 50 GB)
    for a in range(0, len(rows), step):
        r, c = rows[a:a + step], cols[a:a + step]
        su, sv = to_px((c + u0)[:, None] + ou), to_px((r + v0)[:, None] + ov)
        block[r, c] = inside(_rays(camera, np.stack([su, sv], axis=-1))).mean(axis=1)
    return (slice(v0, v1 + 1), slice(u0, u1 + 1)), block


def _number(scene, key, default, ok, what, integer=False, name=None):
    """``scene[key]`` (``default`` when absent) checked: a finite number (an integer with ``integer``) for which
    ``ok`` holds; else a `SceneError` that says ``what`` it must be (and names it ``name``, default the key)."""
    v = scene.get(key, default)
    if (isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or (integer and v != int(v))
            or not ok(v)):
        raise SceneError(f"scene: {name or repr(key)} must be {what}, got {v!r}")
    return int(v) if integer else float(v)


def _vector(value, shape, what):
    """A finite float array of ``shape`` from a scene's list, or a `SceneError` naming ``what``."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.isfinite(a).all():
        raise SceneError(f"scene: {what} must be {' x '.join(map(str, shape))} finite numbers, got {value!r}")
    return a


def _spheres(scene):
    """The scene's spheres as ``(centre (3,), radius)`` pairs, checked."""
    spheres = scene.get("spheres", [])
    if not isinstance(spheres, list):
        raise SceneError("scene: 'spheres' must be a list of {\"center\": [x, y, z], \"radius\": r}")
    out = []
    for i, sp in enumerate(spheres):
        if not isinstance(sp, dict) or "center" not in sp or "radius" not in sp:
            raise SceneError(f"scene: sphere {i} must be {{\"center\": [x, y, z], \"radius\": r}}")
        refuse_unknown_keys(sp, ("center", "radius"), f"scene: sphere {i}: ", SceneError)
        out.append((_vector(sp["center"], (3,), f"sphere {i}'s 'center'"),
                    _number(sp, "radius", None, lambda v: v > 0, "a number > 0", name=f"sphere {i}'s 'radius'")))
    return out


def _load(value, loader, from_dict, base, what, kinds):
    if isinstance(value, kinds):  # (from Python: the object itself)
        return value
    if isinstance(value, str):
        return loader(value if os.path.isabs(value) else os.path.join(base, value))
    if isinstance(value, dict):
        return from_dict(value)
    raise SceneError(f"scene: '{what}' must be an object or a file name")


SCENE_KEYS = ("camera", "target", "target_pose", "spheres", "polarity", "background", "foreground", "blur_px", "noise",
              "poisson_gain", "bit_depth", "gamma", "supersample", "psf_oversample", "seed")


def _nesting(target) -> np.ndarray:
    """Per circle, how many of the target's circles of a larger radius hold it: on their plane, and within
    them. Circles nested in one another alternate between the foreground and the background, as a washer's
    two edges or a ring marker's bands do; circles side by side are each the foreground."""
    depth = np.zeros(len(target), np.int64)
    r_min = target.radius.min()
    holders = np.nonzero(target.radius > r_min)[0]
    if not len(holders):  # (a grid of one size: nothing nested)
        return depth
    from scipy.spatial import cKDTree

    tree = cKDTree(target.center)
    tol = 1e-9 * max(np.abs(target.center).max(), target.radius.max())
    for j in holders:
        near = np.array(tree.query_ball_point(target.center[j], target.radius[j] - r_min + tol), dtype=np.int64)
        d = target.center[near] - target.center[j]
        held = ((target.radius[near] < target.radius[j])
                & (np.linalg.norm(d, axis=1) + target.radius[near] <= target.radius[j] + tol)
                & (np.abs(d @ target.normal[j]) <= tol) & (np.abs(target.normal[near] @ target.normal[j]) > 1 - 1e-9))
        depth[near[held]] += 1
    return depth


def _check_memory(fine, k):
    """Refuse, before the work, a render whose fine grid (three float64 copies of it) exceeds the machine's memory."""
    need = 3 * 8 * fine[0] * fine[1]
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # (no sysconf: Windows)
        return
    if need > have:
        raise SceneError(f"scene: rendering {fine[1] // k} x {fine[0] // k} pixels at psf_oversample {k} needs about "
                         f"{need / 2**30:.3g} GiB, more than this machine's {have / 2**30:.3g} GiB (lower "
                         "psf_oversample, or render a smaller camera)")


def render(scene: dict, base_dir: str = "."):
    """Render a scene; returns ``(image, truth)`` (image uint8 or uint16, truth a dict)."""
    if not isinstance(scene, dict):
        raise SceneError("a scene must be a JSON object")
    if "camera" not in scene:
        raise SceneError("scene: missing key 'camera'")
    refuse_unknown_keys(scene, SCENE_KEYS, "scene: ", SceneError)
    try:
        camera = _load(scene["camera"], load_camera, camera_from_dict, base_dir, "camera", CAMERAS)
        target = (_load(scene["target"], load_target, target_from_dict, base_dir, "target", Target)
                  if "target" in scene else None)
    except (CameraFileError, TargetError) as e:
        raise SceneError(f"scene: {e}") from None
    polarity = scene.get("polarity", "dark")
    if polarity not in ("dark", "bright"):
        raise SceneError("scene: 'polarity' must be 'dark' or 'bright'")
    bits = scene.get("bit_depth", 8)
    if bits not in (8, 16) or isinstance(bits, bool):
        raise SceneError("scene: 'bit_depth' must be 8 or 16")
    full = 2**bits - 1
    scale = full / 255.0
    any_number = (lambda v: True), "a number"
    bg = _number(scene, "background", (200 if polarity == "dark" else 15) * scale, *any_number)
    fg = _number(scene, "foreground", (15 if polarity == "dark" else 200) * scale, *any_number)
    blur = _number(scene, "blur_px", 0.7, lambda v: v >= 0, "a number >= 0")
    noise = _number(scene, "noise", 1.0 * scale, lambda v: v >= 0, "a number >= 0")
    gain = (None if scene.get("poisson_gain") is None else
            _number(scene, "poisson_gain", None, lambda v: v > 0, "a number > 0 (or null: no shot noise)"))
    S = _number(scene, "supersample", 16, lambda v: v >= 1, "an integer >= 1", integer=True)
    # The optics blur the light before the pixels integrate it: blur on a grid
    # k times finer, then average k x k cells into each pixel (k = 1 blurs the
    # pixel values themselves, a cruder model that is faster).
    k = _number(scene, "psf_oversample", 4, lambda v: v >= 1, "an integer >= 1", integer=True)
    seed = _number(scene, "seed", 0, lambda v: v >= 0, "an integer >= 0", integer=True)
    spheres = _spheres(scene)
    pose = scene.get("target_pose", {})
    if not isinstance(pose, dict):
        raise SceneError("scene: 'target_pose' must be {\"R\": 3 x 3, \"T\": [3]}")
    refuse_unknown_keys(pose, ("R", "T"), "scene: target_pose: ", SceneError)  # (a "t" left the target at 0)
    R_w_t = _vector(pose.get("R", np.eye(3)), (3, 3), "target_pose 'R'")
    T_w_t = _vector(pose.get("T", np.zeros(3)), (3,), "target_pose 'T'")
    try:  # the truth's camera is the one that stored the image
        check_rotation(R_w_t, "target_pose 'R'")
        camera = dataclasses.replace(camera, gamma=scene.get("gamma", camera.gamma))
    except CameraError as e:
        raise SceneError(f"scene: {e}") from None
    gamma = camera.gamma
    rng = np.random.default_rng(seed)
    shape = (camera.height, camera.width)
    fine = (camera.height * k, camera.width * k)
    _check_memory(fine, k)
    H_px = camera.H_px_from_image
    coverage = np.zeros(fine)
    truth = {"camera": camera.to_dict(), "image_size": [camera.width, camera.height], "circles": [], "spheres": [],
             "background": bg, "foreground": fg, "blur_px": blur, "noise": noise, "gamma": float(gamma),
             "not_in_view": {"circles": [], "spheres": []}}

    if target is not None:
        depth = _nesting(target)
        nested = []  # (slices, block, sign): taken off (or put back) once the outermost circles are all in
        for i in range(len(target)):
            c_w = R_w_t @ target.center[i] + T_w_t
            n_w = R_w_t @ target.normal[i]
            c_c = camera.world_to_camera(c_w)
            n_c = camera.R @ n_w
            if n_c @ c_c > 0:  # face the camera
                n_c, n_w = -n_c, -n_w
            r = float(target.radius[i])
            # (A circle whose centre is behind the camera may still reach in front of it, into view.)
            box = _coverage(camera, lambda rays: _inside_circle(rays, c_c, n_c, r), circle_rim(c_c, n_c, r, 720)[0],
                            S, fine, k)
            if box is None or not box[1].any():
                truth["not_in_view"]["circles"].append(int(target.ids[i]))
                continue
            (sv, su), block = box
            if depth[i]:
                nested.append((sv, su, block, (-1.0) ** depth[i]))
            else:
                coverage[sv, su] = np.maximum(coverage[sv, su], block)
            touches = sv.start < k and block[:k].any() or sv.stop > fine[0] - k and block[-k:].any() or \
                su.start < k and block[:, :k].any() or su.stop > fine[1] - k and block[:, -k:].any()
            k_img = circle_conic(c_c, n_c, r, camera.focal)
            k_px = transform_conic(k_img, H_px)
            e = conic_to_ellipse(k_px)
            center_px = camera.project(c_w)
            truth["circles"].append({
                "id": int(target.ids[i]), "radius": r, "center_cam": c_c.tolist(), "normal_cam": n_c.tolist(),
                "center_world": c_w.tolist(), "normal_world": n_w.tolist(), "conic_image": k_img.tolist(),
                "conic_px": k_px.tolist(),
                # (None where the circle reaches behind the lens's plane: its image is a hyperbola's branch, and
                # its centre may be behind the camera. They were NaN, which JSON has not got.)
                "ellipse_px": {"center": e.center.tolist(), "semi_axes": e.semi_axes.tolist(),
                               "angle_deg": float(e.angle_deg)} if np.isfinite(e.semi_axes).all() else None,
                "projected_center_px": center_px.tolist() if np.isfinite(center_px).all() else None,
                "touches_border": bool(touches),
            })
        for sv, su, block, sign in nested:  # exact within the circle round each: the ring's coverage
            coverage[sv, su] += sign * block
    for sphere_id, (c_w, r) in enumerate(spheres):
        c_c = camera.world_to_camera(c_w)
        d = np.linalg.norm(c_c)
        box = None
        if c_c[2] > 0 and d > r:  # (else behind the camera, or round it)
            axis = c_c / d
            rim_center, rim_radius = c_c * (1 - r * r / (d * d)), r * np.sqrt(d * d - r * r) / d
            rim = circle_rim(rim_center, axis, rim_radius, 720)[0]
            box = _coverage(camera, lambda rays: _inside_sphere(rays, c_c, r), rim, S, fine, k)
        if box is None or not box[1].any():
            truth["not_in_view"]["spheres"].append(sphere_id)
            continue
        (sv, su), block = box
        coverage[sv, su] = np.maximum(coverage[sv, su], block)
        k_img = sphere_conic(c_c, r, camera.focal)
        truth["spheres"].append({"id": sphere_id, "radius": r, "center_cam": c_c.tolist(), "center_world": c_w.tolist(),
                                 "conic_image": k_img.tolist(), "conic_px": transform_conic(k_img, H_px).tolist()})

    if blur > 0:
        coverage = gaussian_filter(coverage, blur * k, mode="nearest", truncate=5.0)
    if k > 1:
        coverage = coverage.reshape(camera.height, k, camera.width, k).mean(axis=(1, 3))
    image = bg + (fg - bg) * coverage
    if gain is not None:
        image = rng.poisson(np.clip(image, 0, None) * gain) / gain
    if noise > 0:
        image = image + rng.normal(0.0, noise, shape)
    # What a camera saturates (`refine.clip_levels` models it): said, since a scene's levels may not mean it.
    truth["clipped_pixels"] = int(np.count_nonzero((image < 0) | (image > full)))
    image = np.clip(image, 0, full)
    if gamma != 1:
        image = full * (image / full) ** (1.0 / gamma)
    image = np.rint(image).astype(np.uint8 if bits == 8 else np.uint16)
    return image, truth


def simulate(scene_path, out_path) -> dict:
    """Render ``SCENE.json`` to ``out_path`` (PNG) and the truth to ``<out_path stem>.truth.json``."""
    import cv2

    scene = read_json(scene_path, "scene", SceneError)
    image, truth = render(scene, os.path.dirname(os.path.abspath(scene_path)))
    if not cv2.imwrite(os.fspath(out_path), image):
        raise SceneError(f"cannot write image {out_path}")
    truth_path = os.path.splitext(os.fspath(out_path))[0] + ".truth.json"
    truth["image"] = os.fspath(out_path)
    with open(truth_path, "w", encoding="utf-8") as fh:
        json.dump(truth, fh, indent=1, allow_nan=False)
    out = {"image": os.fspath(out_path), "truth": truth_path, "circles": len(truth["circles"]),
           "spheres": len(truth["spheres"])}
    if truth["not_in_view"]["circles"] or truth["not_in_view"]["spheres"]:
        out["not_in_view"] = truth["not_in_view"]
    if truth["clipped_pixels"]:
        out["clipped_pixels"] = truth["clipped_pixels"]
    return out
