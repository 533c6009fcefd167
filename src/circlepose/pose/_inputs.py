"""Shape checks shared by the batched solvers."""

from __future__ import annotations

import numpy as np

from ..conics import as_conic_coefficients


def conic_rows(conics):
    """``(N, 6)`` contiguous coefficients and whether the input was a single conic."""
    try:
        c = np.asarray(conics)
    except ValueError:  # (numpy's "inhomogeneous shape")
        raise ValueError("conics must be an (N, 6) or (N, 3, 3) array of numbers: rows of unequal length") from None
    if c.dtype.kind not in "fiub":
        raise ValueError(f"conics must be numeric, got dtype {c.dtype}")
    single = c.shape in ((6,), (3, 3))
    # ((2, 3, 6) was taken as six rows: a batch of batches comes back flat, so its shape is the caller's to undo.)
    if not (single or (c.ndim == 2 and c.shape[1] == 6) or (c.ndim == 3 and c.shape[1:] == (3, 3))):
        hint = " (a batch of batches: reshape it to (-1, 6) first)" if c.ndim > 2 and c.shape[-1] == 6 else ""
        raise ValueError(f"conics must have shape (N, 6) or (N, 3, 3), got {c.shape}{hint}")
    coeffs = as_conic_coefficients(c.astype(float, copy=False))
    return np.ascontiguousarray(coeffs.reshape(-1, 6)), single


def per_row(value, n: int, name: str) -> np.ndarray:
    """A scalar or ``(N,)`` parameter as a float array of length 1 or N."""
    if isinstance(value, (str, bytes)):  # ("2" was taken as 2, "x" said numpy's "could not convert")
        raise ValueError(f"{name} must be a number or an array of them, got {value!r}")
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or an array of them, got {value!r}") from None
    if v.ndim == 0:
        return v.reshape(1)
    if v.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {v.shape}")
    return np.ascontiguousarray(v)
