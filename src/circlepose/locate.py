"""The whole system (seed Section V-B): image + camera -> every circle's 3-D pose, camera and world frames.

Steps: the image stage (`ellipses.find_ellipses`: edge points undistorted to
the image plane before the fit, the seed's order), circle pose from each
image-plane conic (`pose.circle_pose`, both solutions), then the two-fold
ambiguity resolved when there is information to resolve it:

- ``coplanar``: all circles lie on one plane. Each solution's normal votes;
  the normal with most circles within ``COPLANAR_TOL_DEG`` of it wins, its
  mean over those circles is the plane's normal, and each circle takes its
  solution nearest to it. A circle with no solution within the tolerance,
  or whose centre lies off the common plane by more than ``PLANE_TOL`` of
  its radius, is reported as an outlier (``chosen: null``), not forced.
- ``second`` image with ``shift``: the seed's two views (camera moved
  ``shift`` along its +z), which also gives each circle's radius
  (`pose.two_view_pose`); circles are matched between the views by their
  image centres, which move radially from the principal point.
- nothing: both solutions, ``chosen: null``.

Each single-view solution also carries how well the image fixes it:
``center_std`` (standard deviations of x, y, z in the camera frame) and
``normal_std_deg`` (the normal's RMS angular error), the image fit's
covariance carried through the pose (`pose.uncertainty`); measured on
rendered plates, the actual errors' RMS is within 10% of them.

``sphere=True`` locates spheres instead (`pose.sphere_center`).
World-frame poses use the camera file's ``R``, ``T`` (``X_cam = R X_world + T``).
"""

from __future__ import annotations

import numpy as np

from .conics import conic_to_ellipse
from .ellipses import find_ellipses
from .pose.uncertainty import angle_std_deg, pose_covariance
from .pose import circle_pose, sphere_center, two_view_pose

__all__ = ["COPLANAR_TOL_DEG", "locate"]

COPLANAR_TOL_DEG = 3.0
PLANE_TOL = 0.5  # of the radius


def _vec(a):
    return None if a is None else [float(x) for x in a]


def _choose_coplanar(normals, valid, centers, radius):
    """Common normal by voting; returns (chosen index or None per circle, plane normal, plane offset)."""
    cands = normals[valid]
    if not len(cands):
        return [None] * len(normals), None, None
    cos_tol = np.cos(np.radians(COPLANAR_TOL_DEG))
    best, best_votes = None, -1
    for c in cands:
        votes = np.sum(np.any((normals @ c > cos_tol) & valid, axis=1))
        if votes > best_votes:
            best, best_votes = c, votes
    for _ in range(2):  # vote, then refine the common normal on its inliers
        dots = np.where(valid, normals @ best, -2.0)
        k = np.argmax(dots, axis=1)
        ok = dots[np.arange(len(k)), k] > cos_tol
        if not ok.any():
            return [None] * len(normals), None, None
        m = normals[np.arange(len(k)), k][ok].mean(axis=0)
        best = m / np.linalg.norm(m)
    chosen = [int(k[i]) if ok[i] else None for i in range(len(k))]
    pts = np.array([centers[i, c] for i, c in enumerate(chosen) if c is not None])
    offset = float(np.median(pts @ best))
    for i, c in enumerate(chosen):
        if c is not None and abs(centers[i, c] @ best - offset) > PLANE_TOL * radius:
            chosen[i] = None
    return chosen, best, offset


def _kabsch(src, dst):
    """R, t minimising |R src + t - dst| (rows are points)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def _match_target(target, centers, normals, valid, radius_ok, prefer=None):
    """Ids of the detected circles from the target's layout, with no pose known.

    Every pair (detected circle, its nearest detected neighbour) against every
    target pair at the same distance gives, with each of the two solutions of
    the first circle, a hypothesis for the target's pose; the one that puts
    the most target circles on detected ones wins (ties, e.g. a symmetric
    grid's 180-degree turn, go to the smallest ``prefer(R, t)``, e.g. the
    distance to the pose that the camera file's world frame implies). Returns
    ``(ids per detected circle or -1, chosen solution per circle, R, t)``.
    """
    n = len(centers)
    tc, tn = target.center, target.normal
    best = (-1, None)
    if n < 3:
        return [-1] * n, [None] * n, None, None
    cos_5 = np.cos(np.radians(5))
    flat = centers.reshape(-1, 3)  # every solution's centre, for scoring
    t_dist = np.linalg.norm(tc[:, None] - tc[None], axis=2)
    for i in range(n):
        for si in range(2):
            if not valid[i, si]:
                continue
            ci, ni = centers[i, si], normals[i, si]
            # Its nearest neighbour on the plane of this solution.
            cand = [(np.linalg.norm(centers[j, sj] - ci), j, sj) for j in range(n) if j != i for sj in range(2)
                    if valid[j, sj] and abs(normals[j, sj] @ ni) > cos_5]
            if not cand:
                continue
            dist, j, sj = min(cand)
            for a, b in zip(*np.nonzero(np.abs(t_dist - dist) <= 0.1 * dist)):
                # Pose from the two centres and the normal.
                src = np.array([tc[a], tc[b], tc[a] + tn[a] * dist])
                dst = np.array([ci, centers[j, sj], ci - ni * dist])  # target normals face away
                R, t = _kabsch(src, dst)
                pred = tc @ R.T + t
                dd = np.linalg.norm(pred[:, None, :] - flat[None], axis=2)
                score = int(np.sum(dd.min(axis=1) < 0.25 * dist))
                if score > best[0] or (score == best[0] and prefer is not None
                                       and prefer(R, t) < prefer(*best[1]) - 1e-9):
                    best = (score, (R, t))
            if best[0] == len(tc) and prefer is None:
                break
        if best[0] == len(tc) and prefer is None:
            break
    if best[1] is None:
        return [-1] * n, [None] * n, None, None
    R, t = best[1]
    pred = tc @ R.T + t
    ids, chosen = [-1] * n, [None] * n
    for i in range(n):
        best_d = radius_ok  # a circle farther than its radius from every predicted one is no target circle
        for s in range(2):
            if valid[i, s]:
                d = np.linalg.norm(pred - centers[i, s], axis=1)
                k = int(np.argmin(d))
                if d[k] < best_d:
                    ids[i], chosen[i], best_d = int(target.ids[k]), s, d[k]
    return ids, chosen, R, t


def locate(image, camera, radius=None, *, coplanar=False, second=None, shift=None, sphere=False,
           polarity="auto", target=None) -> dict:
    """Locate every circle (or sphere) in an image; the `circlepose locate` result as a dict.

    ``target`` (a `target.Target`) matches the circles to its ids, chooses each
    one's solution from the layout, and adds the target's pose
    (``R_cam_from_target``, ``t_cam_from_target``; with the camera's pose also
    ``R_world_from_target``, ``t_world_from_target``). Each circle's own radius
    from the target is used (``radius`` may be None).
    """
    found = [f for f in find_ellipses(image, camera=camera, polarity=polarity) if "conic_image" in f]
    out = []
    if sphere:
        if not found:
            return {"spheres": []}
        centers, status = sphere_center(np.array([f["conic_image"] for f in found]), camera.focal, radius,
                                        return_status=True)
        for f, c, s in zip(found, centers, status):
            rec = _ellipse_part(f)
            ok = s == 0
            rec["center"] = _vec(c) if ok else None
            rec["center_world"] = _vec(camera.camera_to_world(c)) if ok else None
            out.append(rec)
        return {"spheres": out}
    if not found:
        return {"circles": []}
    conics = np.array([f["conic_image"] for f in found])
    if target is not None:
        return _with_target(found, conics, camera, target, radius)
    if second is not None:
        return {"circles": _two_view(found, conics, camera, second, shift, polarity)}
    pose = circle_pose(conics, camera.focal, radius)
    std = _pose_std(found, camera, radius, pose)
    chosen = [None] * len(found)
    plane = None
    if coplanar:
        chosen, n_plane, d_plane = _choose_coplanar(pose.normal, pose.valid, pose.center, radius)
        if n_plane is not None:
            plane = {"normal": _vec(n_plane), "offset": d_plane,
                     "normal_world": _vec(camera.R.T @ n_plane)}
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        sols = [{"center": _vec(pose.center[i, j]), "normal": _vec(pose.normal[i, j]),
                 "center_std": std[0][i][j], "normal_std_deg": std[1][i][j]}
                for j in range(2) if pose.valid[i, j]]
        rec["solutions"] = sols
        k = chosen[i]
        if len(sols) == 1 and not coplanar:
            k = 0  # head-on: nothing to choose
        rec["chosen"] = k
        if coplanar and k is None:
            rec["outlier"] = True
        if k is not None and pose.valid[i, k]:
            rec["center_world"] = _vec(camera.camera_to_world(pose.center[i, k]))
            rec["normal_world"] = _vec(camera.R.T @ pose.normal[i, k])
        else:
            rec["center_world"] = rec["normal_world"] = None
        if pose.status[i] != 0:
            rec["error"] = pose.reasons[i]
        out.append(rec)
    result = {"circles": out}
    if plane is not None:
        result["plane"] = plane
    return result


def _pose_std(found, camera, radius, pose):
    """Per circle and solution: the centre's standard deviations (camera frame) and the normal's RMS angle,
    from the image-plane fit's covariance (`pose.uncertainty`); None where it is unknown."""
    q = np.array([[*f["ellipse_ideal"]["center"], *f["ellipse_ideal"]["semi_axes"],
                   np.radians(f["ellipse_ideal"]["angle_deg"])] for f in found])
    cov = np.array([f["ellipse_ideal"]["cov"] for f in found])
    known = (np.diagonal(cov, axis1=1, axis2=2) >= 0).all(axis=1)
    cc, nc = pose_covariance(q, np.where(known[:, None, None], cov, 0.0), np.linalg.inv(camera.H_px_from_image),
                             camera.focal, radius, nominal=pose)
    c_std = np.sqrt(np.clip(np.diagonal(cc, axis1=2, axis2=3), 0, None))
    n_std = angle_std_deg(nc)
    return ([[_vec(c_std[i, j]) if known[i] else None for j in range(2)] for i in range(len(found))],
            [[float(n_std[i, j]) if known[i] else None for j in range(2)] for i in range(len(found))])


def _ellipse_part(f):
    return {"ellipse": {"center": f["center"], "semi_axes": f["semi_axes"], "angle_deg": f["angle_deg"]},
            "conic_px": f["conic_px"], "edge_points": f["edge_points"], "fit_rms_px": f["fit_rms_px"]}


def _two_view(found, conics, camera, second, shift, polarity):
    found2 = [f for f in find_ellipses(second, camera=camera, polarity=polarity) if "conic_image" in f]
    out = []
    if not found2:
        for f in found:
            rec = _ellipse_part(f)
            rec.update({"solutions": [], "chosen": None, "center_world": None, "normal_world": None,
                        "radius": None, "error": "not found in the second image"})
            out.append(rec)
        return out
    # Image centres move radially from the principal point when the camera moves along z:
    # match by direction from the principal point (and then distance).
    c1 = conic_to_ellipse(conics).center
    c2 = conic_to_ellipse(np.array([f["conic_image"] for f in found2])).center
    ang1, ang2 = np.arctan2(c1[:, 1], c1[:, 0]), np.arctan2(c2[:, 1], c2[:, 0])
    r1, r2 = np.linalg.norm(c1, axis=1), np.linalg.norm(c2, axis=1)
    pairs = []
    for i in range(len(c1)):
        dang = np.abs(np.angle(np.exp(1j * (ang2 - ang1[i])))) * np.maximum(r1[i], 1e-9)
        cost = dang + 0.1 * np.abs(r2 - r1[i])
        pairs.append(int(np.argmin(cost)))
    k2 = np.array([found2[j]["conic_image"] for j in pairs])
    p = two_view_pose(conics, k2, camera.focal, shift=shift)
    single = circle_pose(conics, camera.focal, np.where(p.valid, p.radius, 1.0))
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        sols = [{"center": _vec(single.center[i, j]), "normal": _vec(single.normal[i, j])}
                for j in range(2) if single.valid[i, j]]
        rec["solutions"] = sols
        if p.valid[i]:
            dots = [abs(np.dot(single.normal[i, j], p.normal[i])) if single.valid[i, j] else -1 for j in range(2)]
            k = int(np.argmax(dots))
            rec["chosen"] = k if len(sols) > 1 else 0
            rec["radius"] = float(p.radius[i])
            rec["center_world"] = _vec(camera.camera_to_world(p.center[i]))
            rec["normal_world"] = _vec(camera.R.T @ p.normal[i])
            rec["two_view"] = {"center": _vec(p.center[i]), "normal": _vec(p.normal[i]),
                               "normal_angle_deg": float(p.normal_angle_deg[i]),
                               "center_residual": float(p.center_residual[i])}
        else:
            rec.update({"chosen": None, "radius": None, "center_world": None, "normal_world": None,
                        "error": "the two views do not agree on this circle"})
        out.append(rec)
    return out


def overlay(image, camera, result, path) -> None:
    """Draw what `locate` found: ellipses, centres, chosen normals as arrows, ids."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float64), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    canvas = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    S = 16  # subpixel drawing: coordinates in 1/16 px

    def px(p_cam):
        uv = camera.image_to_pixel(camera.focal * np.asarray(p_cam[:2]) / p_cam[2])
        return tuple(int(round(x * S)) for x in uv)

    items = result.get("circles", result.get("spheres", []))
    for k, c in enumerate(items):
        e = c["ellipse"]
        center = tuple(int(round(x * S)) for x in e["center"])
        axes = tuple(int(round(x * S)) for x in e["semi_axes"])
        cv2.ellipse(canvas, center, axes, e["angle_deg"], 0, 360, (0, 200, 0), 1, cv2.LINE_AA, 4)
        cv2.drawMarker(canvas, tuple(int(round(x)) for x in e["center"]), (0, 0, 255), cv2.MARKER_CROSS, 6, 1)
        sols = c.get("solutions", [])
        for j, sol in enumerate(sols):
            chosen = c.get("chosen") == j
            colour = (0, 140, 255) if chosen else (160, 160, 160)
            if c.get("chosen") is not None and not chosen:
                continue
            ctr = np.array(sol["center"])
            tip = ctr + 2.0 * np.linalg.norm(ctr) * 0.02 * np.array(sol["normal"])
            if tip[2] > 0:
                cv2.arrowedLine(canvas, px(ctr), px(tip), colour, 1, cv2.LINE_AA, 4, 0.2)
        label = str(c.get("id", k))
        cv2.putText(canvas, label, (int(e["center"][0] + e["semi_axes"][0] * 0.8), int(e["center"][1] - e["semi_axes"][0] * 0.8)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"cannot write {path}")


CSV_COLUMNS = ["id", "u", "v", "a", "b", "angle_deg", "solution", "chosen", "x", "y", "z", "nx", "ny", "nz",
               "xw", "yw", "zw", "nxw", "nyw", "nzw", "radius", "x_std", "y_std", "z_std", "normal_std_deg"]


def to_csv(result) -> str:
    """One row per solution (and one empty row for a circle without any)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    items = result.get("circles", result.get("spheres", []))
    for k, c in enumerate(items):
        e = c["ellipse"]
        head = [k, *e["center"], *e["semi_axes"], e["angle_deg"]]
        if "solutions" not in c:  # a sphere
            w.writerow(head + [0, 1] + (c["center"] or [""] * 3) + [""] * 3 + (c["center_world"] or [""] * 3)
                       + [""] * 8)
            continue
        if not c["solutions"]:
            w.writerow(head + [""] * (len(CSV_COLUMNS) - len(head)))
        for j, sol in enumerate(c["solutions"]):
            chosen = c["chosen"] == j
            world = (c["center_world"] or [""] * 3) + (c["normal_world"] or [""] * 3) if chosen else [""] * 6
            std = (sol.get("center_std") or [""] * 3) + [sol.get("normal_std_deg", "") or ""]
            w.writerow(head + [j, int(chosen)] + sol["center"] + sol["normal"] + world + [c.get("radius", "")] + std)
    return buf.getvalue().rstrip("\n")


def _with_target(found, conics, camera, target, radius):
    r = float(np.median(target.radius)) if radius is None else radius
    pose = circle_pose(conics, camera.focal, r)
    has_pose = not (np.allclose(camera.R, np.eye(3)) and np.allclose(camera.T, 0))

    def prefer(R, t):  # the camera file's world frame is the target's: target pose ~ camera pose
        return np.linalg.norm(R - camera.R) + np.linalg.norm(t - camera.T) / max(np.linalg.norm(camera.T), 1.0)

    ids, chosen, R, t = _match_target(target, pose.center, pose.normal, pose.valid, r,
                                      prefer=prefer if has_pose else None)
    row_of = {int(k): i for i, k in enumerate(target.ids)}
    out = []
    for i, f in enumerate(found):
        rec = _ellipse_part(f)
        rec["id"] = ids[i] if ids[i] >= 0 else None
        k = chosen[i]
        # A matched circle's poses scale with its own radius from the layout.
        scale = float(target.radius[row_of[ids[i]]]) / r if k is not None and ids[i] >= 0 else 1.0
        rec["solutions"] = [{"center": _vec(scale * pose.center[i, j]), "normal": _vec(pose.normal[i, j])}
                            for j in range(2) if pose.valid[i, j]]
        if k is not None and ids[i] >= 0:
            rec["chosen"] = k
            rec["center_world"] = _vec(camera.camera_to_world(scale * pose.center[i, k]))
            rec["normal_world"] = _vec(camera.R.T @ pose.normal[i, k])
        else:
            rec.update({"chosen": None, "center_world": None, "normal_world": None, "outlier": True})
        out.append(rec)
    result = {"circles": out}
    if R is not None:
        # Refit the target's pose on every matched circle's chosen centre.
        m = [(row_of[c["id"]], np.array(c["solutions"][c["chosen"]]["center"]))
             for c in out if c["chosen"] is not None]
        if len(m) >= 3:
            R, t = _kabsch(target.center[[a for a, _ in m]], np.array([b for _, b in m]))
        result["target_pose"] = {"R_cam_from_target": R.tolist(), "t_cam_from_target": _vec(t),
                                 "R_world_from_target": (camera.R.T @ R).tolist(),
                                 "t_world_from_target": _vec(camera.R.T @ (t - camera.T)),
                                 "matched": int(sum(c["id"] is not None for c in out))}
    return result
