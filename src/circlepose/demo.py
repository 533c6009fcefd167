"""``circlepose demo``: the seed's Section V-A examples computed live beside its printed values."""

from __future__ import annotations

import numpy as np

from . import seed
from .eig3 import eig_sym3
from .forward import circle_conic, sphere_conic
from .pose import circle_pose, sphere_center, two_view_pose
from .pose.cone import cone_matrix


def _fmt(v, nd=4):
    return "(" + ", ".join(f"{x:.{nd}f}" for x in np.atleast_1d(v)) + ")"


def _lambdas(conic, focal):
    lam, _, _ = eig_sym3(cone_matrix(conic, focal)[None])
    return lam[0]


def _exact_conics():
    """The examples' conics computed from their exact set-ups (not the printed 3 decimals)."""
    c1 = seed.CENTER_CAM1
    n1 = seed.NORMAL_CAM1
    c2 = c1 - np.array([0.0, 0.0, seed.SHIFT])
    scale = seed.PRINTED_CONIC1[2]  # show them at the paper's scale (C = 225)
    k1 = circle_conic(c1, n1, seed.RADIUS, seed.FOCAL)
    k2 = circle_conic(c2, n1, seed.RADIUS, seed.FOCAL)
    ks = sphere_conic(seed.SPHERE_CENTER, seed.SPHERE_RADIUS, seed.SPHERE_FOCAL)
    return (k1 * scale / k1[2], k2 * seed.PRINTED_CONIC2[2] / k2[2],
            ks * seed.PRINTED_SPHERE_CONIC[0] / ks[0])


def compute() -> dict:
    """Every quantity the examples print: seed value, from the printed conic, from the exact set-up."""
    exact1, exact2, exact_s = _exact_conics()
    rows = []

    def row(example, name, printed, from_printed, from_exact):
        rows.append({"example": example, "quantity": name, "seed": np.asarray(printed, float).tolist(),
                     "from_printed_conic": np.asarray(from_printed, float).tolist(),
                     "from_exact_setup": np.asarray(from_exact, float).tolist()})

    def match(sols, target):
        """The solution whose normal is closest (up to sign) to the printed one."""
        valid = [k for k in range(2) if sols.valid[k]]
        return max(valid, key=lambda k: abs(np.dot(sols.normal[k], target)))

    ex = "V-A-1 known radius"
    row(ex, "lambdas", seed.PRINTED_LAMBDAS1, _lambdas(seed.PRINTED_CONIC1, 1.0), _lambdas(exact1, 1.0))
    pp, pe = circle_pose(seed.PRINTED_CONIC1, 1.0, seed.RADIUS), circle_pose(exact1, 1.0, seed.RADIUS)
    for name, target in zip(("normal V11", "normal V12"), seed.PRINTED_NORMALS1):
        row(ex, name, target, pp.normal[match(pp, target)], pe.normal[match(pe, target)])
    k_p, k_e = match(pp, seed.PRINTED_NORMALS1[0]), match(pe, seed.PRINTED_NORMALS1[0])
    row(ex, "center (with V11)", seed.PRINTED_CENTER1, pp.center[k_p], pe.center[k_e])

    ex = "V-A-2 unknown radius"
    row(ex, "lambdas, view 2", seed.PRINTED_LAMBDAS2, _lambdas(seed.PRINTED_CONIC2, 1.0), _lambdas(exact2, 1.0))
    qp, qe = circle_pose(seed.PRINTED_CONIC2, 1.0, 1.0), circle_pose(exact2, 1.0, 1.0)
    for name, target in zip(("normal V'11", "normal V'12"), seed.PRINTED_NORMALS2):
        sign_p = np.sign(np.dot(qp.normal[match(qp, target)], target))
        sign_e = np.sign(np.dot(qe.normal[match(qe, target)], target))
        row(ex, name + " (sign as printed)", target, sign_p * qp.normal[match(qp, target)],
            sign_e * qe.normal[match(qe, target)])
    tp = two_view_pose(seed.PRINTED_CONIC1, seed.PRINTED_CONIC2, 1.0, shift=seed.SHIFT)
    te = two_view_pose(exact1, exact2, 1.0, shift=seed.SHIFT)
    row(ex, "radius", seed.PRINTED_RADIUS2, tp.radius, te.radius)
    row(ex, "center", seed.PRINTED_CENTER2, tp.center, te.center)
    row(ex, "normal (common)", seed.PRINTED_NORMALS1[0], tp.normal, te.normal)

    ex = "V-A-3 sphere"
    row(ex, "lambdas", seed.PRINTED_SPHERE_LAMBDAS, _lambdas(seed.PRINTED_SPHERE_CONIC, seed.SPHERE_FOCAL),
        _lambdas(exact_s, seed.SPHERE_FOCAL))
    cp = sphere_center(seed.PRINTED_SPHERE_CONIC, seed.SPHERE_FOCAL, seed.SPHERE_RADIUS)
    ce = sphere_center(exact_s, seed.SPHERE_FOCAL, seed.SPHERE_RADIUS)
    row(ex, "distance z'_o", seed.PRINTED_SPHERE_DISTANCE, np.linalg.norm(cp), np.linalg.norm(ce))
    row(ex, "center", seed.PRINTED_SPHERE_CENTER, cp, ce)
    return {"section": "V-A", "rows": rows,
            "notes": ["the seed prints b = 225 for the sphere's cone; its own cone has 255 y^2",
                      "'from printed conic' starts from the paper's 3-decimal coefficients; "
                      "'from exact setup' from the conics of its exact transforms"]}


def run_demo(as_json: bool = False, overlay_path: str | None = "demo-out/overlay.png", experiment: bool = True):
    import os
    import sys

    result = compute()
    replica = None
    if experiment:
        from .experiment import format_tables, run

        if overlay_path:
            os.makedirs(os.path.dirname(overlay_path) or ".", exist_ok=True)
        log = (lambda *a: None) if as_json else (lambda msg: print(msg, file=sys.stderr, flush=True))
        if not as_json:
            log("Section V-B replica: rendering the seed's plate at 5 stage heights, calibrating (Tsai), locating ...")
        replica = run(overlay_path, log=log)
    if as_json:
        return {**result, "replica_V_B": replica, "overlay": overlay_path if experiment else None}
    lines = ["circlepose demo: Safaee-Rad et al. (1992), Section V-A, computed live", ""]
    head = f"{'quantity':<28} {'seed prints':<34} {'from printed conic':<34} {'from exact set-up':<34}"
    example = None
    for r in result["rows"]:
        if r["example"] != example:
            example = r["example"]
            lines += ["", f"== {example} ==", head, "-" * len(head)]
        nd = 3 if "lambda" in r["quantity"] or "center" in r["quantity"] or "radius" in r["quantity"] \
            or "distance" in r["quantity"] else 6
        lines.append(f"{r['quantity']:<28} {_fmt(r['seed'], nd):<34} {_fmt(r['from_printed_conic'], nd):<34} "
                     f"{_fmt(r['from_exact_setup'], nd):<34}")
    lines += [""] + [f"note: {n}" for n in result["notes"]]
    if replica is not None:
        lines += ["", "", "circlepose demo: a replica of the seed's Section V-B experiment (rendered images, "
                  "calibrated camera)", "", format_tables(replica)]
        if overlay_path:
            lines.append(f"overlay of the located holes: {overlay_path}")
    return "\n".join(lines)
