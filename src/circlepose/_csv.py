"""CSV output of the command line (``--format csv``): one table for one image or several."""

from __future__ import annotations

import csv
import io


def table(result, columns, rows) -> str:
    """``columns`` and the ``rows(record)`` of one image's record, or of each of several images' ``{"results":
    [...]}`` one after another with an ``image`` column first (failed images: no rows)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    batch = "results" in result
    w.writerow(["image"] * batch + list(columns))
    for r in result["results"] if batch else [result]:
        if "error" not in r:
            for row in rows(r):
                w.writerow(([r["image"]] if batch else []) + row)
    return buf.getvalue().rstrip("\n")
