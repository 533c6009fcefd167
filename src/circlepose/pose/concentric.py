"""Concentric circles: the one pose that coplanar circles about one centre agree on (beyond the seed).

Contract
--------
Input: ``k >= 2`` circles of one plane about one centre (a washer's two
edges, a rim's, a ring marker's bands), each with its two solutions for a
unit radius (`circle.circle_pose`: centres ``(k, 2, 3)``, normals, which
are ``valid``), their deviations (centre ``(k, 2, 3)``, normal in degrees
``(k, 2)``, `uncertainty`) and each circle's radius. Output: which solution
of each circle is the pose they share, and how surely.

Method
------
A circle's two solutions are its cone's two circular sections of its
radius (eqs. 22-30); the true ones of every circle share the centre and
the normal. The false ones do not quite: their normals are the true one
mirrored about each circle's own cone axis, and their centres lie at each
cone's own depth. Every combination of one solution per circle is scored
by ``chi2``, the squared distances of the centres (radius times the unit
solution's) and of the normals (angle) from their weighted means, over the
deviations; the least wins.

Two solutions each, ``2^k`` combinations: the false one differs from the
true one in proportion to the perspective, about ``(r / distance)^2``. At
300 mm a washer of 40 and 30 mm radius seen at 35 degrees has its false
centres 2 mm apart and its false normals 0.4 degrees; at 1000 mm 0.65 mm
and 0.04 degrees: close up the choice is sure, far off the data cannot
make it: `concentric_choice` then chooses nothing (``CHI2_MARGIN``).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

__all__ = ["CHI2_MARGIN", "concentric_choice", "degrees_of_freedom", "shared_pose"]

CHI2_MARGIN = 9.0  # the runner-up's chi2 over the winner's, at least, for a choice (a likelihood ratio of 90)


def degrees_of_freedom(k: int) -> int:
    """``chi2``'s degrees of freedom for ``k`` circles: each beyond the first adds a centre (3) and a normal (2)."""
    return 5 * (k - 1)


def shared_pose(c, n, sc, sn):
    """The weighted means of centres ``c`` (k, 3) with deviations ``sc`` (k, 3) and of unit normals ``n``
    (k, 3) with deviations ``sn`` (k,) degrees: ``(center, normal)``."""
    w = 1.0 / sc ** 2
    normal = (n / sn[:, None] ** 2).sum(axis=0)
    return (w * c).sum(axis=0) / w.sum(axis=0), normal / np.linalg.norm(normal)


def _chi2(c, n, sc, sn):
    """``chi2`` of centres and normals (`shared_pose`'s arguments) about their weighted means."""
    mean_c, mean_n = shared_pose(c, n, sc, sn)
    angle = np.degrees(np.arccos(np.clip(n @ mean_n, -1.0, 1.0)))
    return float((((c - mean_c) / sc) ** 2).sum() + ((angle / sn) ** 2).sum())


def concentric_choice(centers, normals, valid, center_std, normal_std_deg, radii):
    """``(choice, chi2, runner_up)``: per circle the index of its solution in the shared pose, that pose's
    ``chi2`` (`_chi2`) and the next best combination's (inf where there is none).

    ``choice`` is None where no combination has every solution valid, or where the runner-up's ``chi2``
    is within ``CHI2_MARGIN`` of the winner's, the margin scaled by the winner's ``chi2`` per degree of
    freedom (`degrees_of_freedom`) where that is above 1: deviations that understate the errors (a real
    photograph's, 5-13x) make every ``chi2`` as much larger, differences included.

    ``centers``, ``normals`` ``(k, 2, 3)`` for unit radius; ``center_std`` ``(k, 2, 3)`` for unit radius,
    ``normal_std_deg`` ``(k, 2)``, positive; ``radii`` ``(k,)``."""
    r = np.asarray(radii, dtype=float)[:, None]
    scored = []
    for choice in itertools.product(range(2), repeat=len(r)):
        rows = np.arange(len(r)), np.array(choice)
        if not np.asarray(valid)[rows].all():
            continue
        scored.append((_chi2(r * centers[rows], normals[rows], r * center_std[rows], normal_std_deg[rows]), choice))
    if not scored:
        return None, math.inf, math.inf
    scored.sort()
    best, choice = scored[0]
    runner_up = scored[1][0] if len(scored) > 1 else math.inf
    sure = runner_up - best >= CHI2_MARGIN * max(1.0, best / degrees_of_freedom(len(r)))
    return (list(choice) if sure else None), best, runner_up
