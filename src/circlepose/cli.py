"""The ``circlepose`` command line (contract: DESIGN.md, "Command line").

JSON on stdout (or ``--out FILE``); bad input or usage gives one line on
stderr and exit code 2, never a traceback. Heavy imports wait until a
command runs, so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import csv
import gc
import json
import math
import os
import re
import sys

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """Bad input or usage: reported as one line, exit 2."""


class _Parser(argparse.ArgumentParser):
    # argparse takes "-1e-05" for an option (its own matcher knows no exponent, before Python 3.14), so a
    # conic printed by numpy, "--conic 1 0 1 0 0 -1e-05", was "expected 6 arguments".
    _NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$", re.IGNORECASE)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = self._NEGATIVE_NUMBER

    def error(self, message):  # one line instead of usage + message
        raise UsageError(f"{message} (see '{self.prog} --help')")


def _positive(name, least=None):
    """An argument's parser: a finite number > 0 (or ``>= least``)."""
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (math.isfinite(v) and (v > 0 if least is None else v >= least)):
            bound = "> 0" if least is None else f">= {least:g}"
            raise argparse.ArgumentTypeError(f"{name} must be a finite number {bound}, got {text!r}")
        return v

    return parse


GAMMA_HELP = ("the image's tone curve: light = (stored / top)^gamma (default: the camera file's 'gamma', else 1, "
              "linear; sRGB webcams are about 2.2, or fit it with 'calibrate images --gamma fit')")


def _gamma(text):
    """``--gamma``: a positive exponent, or (for calibration) ``fit``."""
    return "fit" if text == "fit" else _positive("gamma")(text)


def _threads(text):
    """``--threads``: an integer >= 0 (0: one per CPU core), as `_threads.thread_count` takes it."""
    from ._threads import thread_count

    try:
        thread_count(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"threads must be an integer >= 0 (0: one per CPU core), "
                                         f"got {text!r}") from None
    return int(text)


CONICS_HELP = "batch: CSV with header A,B,C,D,E,F (other columns are left out), one conic a row"
THREADS_HELP = "fit on this many threads (0: one per CPU core; default 1); the results are the same"


def _detection_args(sp):
    """The blob detection's limits (`detect.DetectParams`), for `ellipses` and `locate`."""
    g = sp.add_argument_group("blob detection (defaults: detect.DetectParams)")
    g.add_argument("--polarity", choices=("auto", "dark", "bright"), default="auto",
                   help="dark blobs on light, bright on dark, or both (default)")
    g.add_argument("--min-area", type=_positive("min-area", 0), metavar="PX", help="smallest blob, pixels (12)")
    g.add_argument("--max-area", type=_positive("max-area", 0), metavar="PX", help="largest blob, pixels (none)")
    g.add_argument("--min-contrast", type=_positive("min-contrast", 0), metavar="LEVELS",
                   help="least contrast to the ring around a blob, in levels of 255 (12)")
    g.add_argument("--window", type=int, metavar="PX", help="the local threshold's window (max(31, min(H, W) / 5))")
    g.add_argument("--include-border", action="store_true", help="keep blobs that touch the image border too")


def _detect_params(args):
    from .detect import DetectParams

    given = {k: getattr(args, k) for k in ("min_area", "max_area", "min_contrast", "window")
             if getattr(args, k) is not None}
    try:
        return DetectParams(polarity=args.polarity, include_border=args.include_border, **given)
    except ValueError as e:
        raise UsageError(str(e).replace("_", "-")) from None


def _number(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _vec(a) -> list[float]:
    return [float(x) for x in a]


def _read_conics_csv(path: str):
    """Rows of a CSV whose header names the columns A, B, C, D, E, F (in any order and case; other columns,
    an id say, are left out): a list of 6-lists or error strings. Spreadsheets' habits are taken: a UTF-8
    byte-order mark (Excel's "CSV UTF-8"), ';' or tabs between the values."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            text = fh.read()
        first = text.split("\n", 1)[0]
        delimiter = ";" if ";" in first and "," not in first else "\t" if "\t" in first and "," not in first else ","
        rows = list(csv.reader(text.splitlines(), delimiter=delimiter))
    except OSError as e:
        raise UsageError(f"cannot read {path}: {e.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise UsageError(f"{path} is not a readable CSV file: {e}") from None
    header = [h.strip().upper() for h in rows[0]] if rows else []
    if any(header.count(name) != 1 for name in "ABCDEF"):
        raise UsageError(f"{path}: the first line must be a header that names the columns A,B,C,D,E,F once each")
    cols = [header.index(name) for name in "ABCDEF"]
    out = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not x.strip() for x in row):
            continue
        if len(row) != len(header):
            out.append(f"line {line_no}: expected {len(header)} values, as the header has, got {len(row)}")
            continue
        try:
            out.append([float(row[c]) for c in cols])
        except ValueError:
            out.append(f"line {line_no}: not a number in {delimiter.join(row)!r}")
    return out


def cmd_pose(args) -> dict | str:
    from .pose import circle_pose

    def solve(conics):
        pose = circle_pose(conics, args.focal, args.radius)
        center, normal, valid = pose.center.tolist(), pose.normal.tolist(), pose.valid.tolist()  # (at once: 5x)
        return pose.status, lambda k: {"solutions": [{"center": center[k][j], "normal": normal[k][j]}
                                                     for j in range(2) if valid[k][j]]}

    return _one_or_batch(args, solve)


def cmd_sphere(args) -> dict | str:
    from .pose import sphere_center

    def solve(conics):
        centers, status = sphere_center(conics, args.focal, args.radius, return_status=True)
        centers = centers.tolist()
        return status, lambda k: {"center": centers[k]}

    return _one_or_batch(args, solve)


def _one_or_batch(args, solve):
    """``--conic``'s result, or for ``--conics FILE.csv`` the text of ``{"results": [...]}``, one per row in order
    and one a line.
    ``solve`` (conics (n, 6)) gives their statuses and the result of the k-th. One conic without a result is a
    `UsageError` that says why; in a batch, such a row, or one that could not be read, gets ``{"error": why}``."""
    import numpy as np

    from .pose import status_message

    if (args.conic is None) == (args.conics is None):
        raise UsageError("give --conic A B C D E F or --conics FILE.csv" if args.conic is None else
                         "give --conic or --conics, not both")
    if args.conics is None:
        status, result = solve(np.array(args.conic, dtype=float).reshape(1, 6))
        if status[0] != 0:
            raise UsageError(status_message(status[0]))
        return result(0)
    # The batch makes millions of lists and dicts, none in a cycle: the cyclic collector's passes over them were
    # 90% of their making (200 000 rows: numpy's tolist 0.59 s an array, 0.05 s without them).
    collecting = gc.isenabled()
    gc.disable()
    try:
        rows = _read_conics_csv(args.conics)
        status, result = solve(np.array([r for r in rows if not isinstance(r, str)]).reshape(-1, 6))
        results, k = [], 0
        for r in rows:
            if isinstance(r, str):
                results.append({"error": r})
                continue
            results.append(result(k) if status[k] == 0 else {"error": status_message(status[k])})
            k += 1
        # One row's result a line: json's indented output is its pure-Python encoder (70% of the run).
        return "{\n  \"results\": [" + ",".join("\n    " + json.dumps(r) for r in results) + "\n  ]\n}"
    finally:
        if collecting:
            gc.enable()


def cmd_pose2(args) -> dict:
    from .pose import two_view_pose

    try:
        p = two_view_pose(args.conic1, args.conic2, args.focal, shift=args.shift)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return {
        "radius": float(p.radius),
        "center": _vec(p.center),
        "normal": _vec(p.normal),
        "normal_angle_deg": float(p.normal_angle_deg),
        "center_residual": float(p.center_residual),
    }


def cmd_calibrate_tsai(args) -> dict:
    from .calibration.tsai import CalibrationError, Sensor, calibrate_tsai, read_willson_points

    from ._json import read_json

    sensor_dict = read_json(args.sensor, "sensor file", UsageError)
    if not isinstance(sensor_dict, dict):
        raise UsageError(f"sensor file {args.sensor} must hold a JSON object")
    if (args.points is None) == (args.image is None) or (args.image is not None) != (args.target is not None):
        raise UsageError("give either POINTS.txt, or --image IMAGE with --target T.json")
    if (args.fit_plates or args.overlay or args.gamma is not None) and args.image is None:  # (--gamma was ignored)
        raise UsageError("--fit-plates, --overlay and --gamma need --image and --target")
    _picture_path(args.overlay)
    try:
        sensor = Sensor.from_dict(sensor_dict)
        if args.image is None:
            world, pixels = read_willson_points(args.points)
            return calibrate_tsai(world, pixels, sensor, method=args.method).to_dict()
        from .calibration.from_image import calibrate_tsai_image

        img = _read_image_arg(args.image)
        res = calibrate_tsai_image(img, _load_target_arg(args.target), sensor, method=args.method,
                                   gamma=1.0 if args.gamma is None else args.gamma, fit_plates=args.fit_plates)
    except CalibrationError as e:
        raise UsageError(str(e)) from None
    if args.overlay:
        _tsai_overlay(img, res, args.overlay)
    out = res.calibration.to_dict()
    out["image"] = args.image
    out["dots"] = [{"id": int(i), "pixel": [float(u), float(v)]} for i, (u, v) in zip(res.ids, res.pixels)]
    # A symmetric target (e.g. two equal plates folded) fits equally well with its ids relabelled.
    out["ids_ambiguous"] = bool(res.runner_up_ratio < 1.05)
    if res.plates:
        out["plates"] = [p.to_dict() for p in res.plates]
    if res.fold_suspect:
        print(f"circlepose: warning: rms {res.calibration.rms_px:.3g} px with the target file's plates, "
              f"{res.plates_fitted_rms_px:.3g} px with their poses fitted: is the card folded otherwise than its "
              "file says? (--fit-plates)", file=sys.stderr)
    return out


def _tsai_overlay(img, res, path):
    """`calibrate tsai --image --overlay`: the dots, their ids and the residuals, magnified so that the largest
    draws about 40 px (1, 2 or 5 times a power of ten, at most 1000)."""
    import numpy as np

    from .calibration.multiview import overlay_calibration

    projected = res.calibration.camera.project(res.world)
    reach = 40.0 / max(float(np.max(np.linalg.norm(res.pixels - projected, axis=1))), 1e-12)
    gain = max([1.0] + [m * 10.0**k for k in range(4) for m in (1, 2, 5) if m * 10.0**k <= min(reach, 1000.0)])
    try:
        overlay_calibration(img, res.pixels, projected, path, gain=gain, labels=res.ids.tolist())
    except OSError as e:
        raise UsageError(f"cannot write the overlay {path}: {e}") from None


def _read_image_arg(path):
    from .ellipses import ImageError, read_image

    try:
        return read_image(path)
    except ImageError as e:
        raise UsageError(str(e)) from None


def _load_target_arg(path):
    from .target import TargetError, load_target

    try:
        return load_target(path)
    except TargetError as e:
        raise UsageError(str(e)) from None


def _load_camera_arg(path):
    from .camera_file import CameraFileError, load_camera

    try:
        return load_camera(path)
    except CameraFileError as e:
        raise UsageError(str(e)) from None


def _check_size(camera, img, name="image"):
    if camera is not None and img is not None and (camera.width, camera.height) != (img.shape[1], img.shape[0]):
        raise UsageError(f"{name} is {img.shape[1]} x {img.shape[0]} but the camera file says "
                         f"{camera.width} x {camera.height}")


def _picture_path(path, folder_made=False):
    """Refuse, before the work, a picture path that OpenCV has no format for, or in a folder that does not exist
    and that the command does not make (`ellipses.check_picture_path`)."""
    from .ellipses import check_picture_path

    if path:
        try:
            check_picture_path(path, folder_made)
        except OSError as e:
            raise UsageError(str(e)) from None


def _each_image(args, one):
    """``one(path, overlay_path)`` for each of ``args.image``. One image: its result, and its error ends the
    command. Several (an extension of DESIGN.md's one-image contract): ``{"results": [...]}`` in order, a
    failed image's entry ``{"image": path, "error": why}`` (also said on stderr, and ``args._failed`` makes
    the exit code 2 once all are done), its overlay ``DIR/STEM.overlay.png`` in the directory
    ``args.overlay``; progress on a terminal."""
    paths, overlay = args.image, args.overlay
    if len(paths) == 1:
        _picture_path(overlay)
        return one(paths[0], overlay)
    if overlay:
        try:
            os.makedirs(overlay, exist_ok=True)
        except OSError as e:
            raise UsageError(f"cannot write overlays to {overlay}: {e.strerror}") from None
    results = []
    for k, path in enumerate(paths):
        if sys.stderr.isatty():
            print(f"circlepose: [{k + 1}/{len(paths)}] {path}", file=sys.stderr, flush=True)
        stem = os.path.splitext(os.path.basename(path))[0]
        try:
            results.append(one(path, os.path.join(overlay, f"{stem}.overlay.png") if overlay else None))
        except UsageError as e:
            why = str(e) if path in str(e) else f"{path}: {e}"
            print(f"circlepose: error: {why}", file=sys.stderr)
            results.append({"image": path, "error": why})
            args._failed = True
    return {"results": results}


def cmd_ellipses(args):
    from .ellipses import ImageError, find_ellipses, overlay, to_csv

    camera = _load_camera_arg(args.camera) if args.camera else None
    params = _detect_params(args)

    def one(path, overlay_path):
        img = _read_image_arg(path)
        _check_size(camera, img)
        try:
            found = find_ellipses(img, camera=camera, params=params, edges=args.edges, refine=args.refine,
                                  gamma=args.gamma, threads=args.threads)
        except ImageError as e:
            raise UsageError(str(e)) from None
        if overlay_path:
            try:
                overlay(img, found, overlay_path)
            except OSError as e:
                raise UsageError(str(e)) from None
        return {"image": path, "ellipses": found}

    result = _each_image(args, one)
    return to_csv(result) if args.format == "csv" else result


def cmd_locate(args):
    from .ellipses import ImageError
    from .location import check_matchable, locate, overlay, to_csv

    camera = _load_camera_arg(args.camera)
    params = _detect_params(args)
    if args.gamma is not None:
        import dataclasses

        camera = dataclasses.replace(camera, gamma=args.gamma)
    if args.second is not None and args.shift is None:
        raise UsageError("--second needs --shift H (the camera's move along its +z)")
    if args.shift is not None and args.second is None:
        raise UsageError("--shift goes with --second IMAGE2")
    if args.shift == 0:  # (else every circle's record says that the views disagree)
        raise UsageError("--shift must not be 0: the camera moves between the two images")
    if args.radius is None and args.second is None and args.target is None:
        raise UsageError("give --radius R (or --target T.json, or --second IMAGE2 --shift H for an unknown radius)")
    if args.target is not None and (args.second is not None or args.sphere or args.coplanar):
        raise UsageError("--target does not combine with --second, --sphere or --coplanar (the layout chooses the "
                         "solutions)")
    if args.handedness is not None and args.target is None:  # (it was ignored)
        raise UsageError("--handedness goes with --target")
    target = _load_target_arg(args.target) if args.target is not None else None
    if target is not None:
        try:
            check_matchable(target)
        except ValueError as e:
            raise UsageError(f"{args.target}: {e}") from None
    if args.sphere and (args.second is not None or args.coplanar):
        raise UsageError("--sphere does not combine with --second or --coplanar")
    if args.second is not None and args.coplanar:
        raise UsageError("--second does not combine with --coplanar: the two views choose the solutions")
    if args.second is not None and len(args.image) > 1:
        raise UsageError("--second goes with one IMAGE")
    if args.second is not None and args.radius is not None:  # (it was ignored)
        raise UsageError("--radius does not combine with --second: the two views measure each circle's radius")
    img2 = _read_image_arg(args.second) if args.second is not None else None
    _check_size(camera, img2, "second image")

    def one(path, overlay_path):
        img = _read_image_arg(path)
        _check_size(camera, img)
        try:
            result = locate(img, camera, args.radius, coplanar=args.coplanar, second=img2, shift=args.shift,
                            sphere=args.sphere, params=params, target=target, handedness=args.handedness or "back",
                            threads=args.threads)
        except ImageError as e:
            raise UsageError(str(e)) from None
        result = {"image": path, **result}
        if "warning" in result:  # (a CSV has no place for it)
            print(f"circlepose: warning: {path}: {result['warning']}", file=sys.stderr)
        if overlay_path:
            try:
                overlay(img, camera, result, overlay_path)
            except OSError as e:
                raise UsageError(str(e)) from None
        return result

    result = _each_image(args, one)
    return to_csv(result) if args.format == "csv" else result


def cmd_simulate(args) -> dict:
    from .simulate import SceneError, simulate

    try:
        return simulate(args.scene, args.out)
    except SceneError as e:
        raise UsageError(str(e)) from None


def cmd_calibrate_images(args) -> dict:
    from .calibration.multiview import TooFewImagesError, calibrate_images

    if args.target_out and not (args.target_shear or args.target_warp or args.target_dots):  # (a copy of T.json)
        raise UsageError("--target-out writes the target's fitted shape: give --target-shear, --target-warp or "
                         "--target-dots")
    target = _load_target_arg(args.target)
    # An unreadable photograph is skipped like one without the grid (a batch never dies on one bad item),
    # said on stderr, and the exit code is 2 (as `_each_image`'s).
    unreadable, readable, images = {}, [], []
    for path in args.images:
        try:
            images.append(_read_image_arg(path))
            readable.append(path)
        except UsageError as e:
            unreadable[path] = str(e)
    if unreadable and not images:
        raise UsageError(next(iter(unreadable.values())) + ("" if len(unreadable) == 1 else
                                                             f" (and {len(unreadable) - 1} more unreadable)"))
    for why in unreadable.values():
        print(f"circlepose: error: {why}", file=sys.stderr)
    args._failed = bool(unreadable)
    try:
        # Progress on a terminal (the dots per image, each pass, the tone curve's search); pipes stay clean.
        log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if sys.stderr.isatty() else None
        terms = [name for name in ("rational", "thin_prism", "tilted") if getattr(args, name)]
        cal = calibrate_images(images, target, handedness=args.handedness, gamma=args.gamma, log=log,
                               distortion=terms,
                               target_shape=[n for n in ("shear", "warp", "dots") if getattr(args, f"target_{n}")],
                               threads=args.threads)
    except TooFewImagesError as e:
        raise UsageError(e.describe(dict(enumerate(readable)))) from None
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.overlay:
        from .calibration.multiview import overlay_calibration, overlay_card

        try:
            os.makedirs(args.overlay, exist_ok=True)
            for i, pts, proj in zip(cal.used, cal.image_points, cal.projected):
                stem = os.path.splitext(os.path.basename(readable[i]))[0]
                overlay_calibration(images[i], pts, proj, os.path.join(args.overlay, f"{stem}.overlay.png"))
            if cal.target_points is not None:  # (--target-dots) how the card departs from the file's grid
                overlay_card(cal.target_points, target.center, os.path.join(args.overlay, "card.png"))
        except OSError as e:
            raise UsageError(f"cannot write overlays to {args.overlay}: {e}") from None
    if args.target_out:
        try:
            with open(args.target_out, "w", encoding="utf-8") as fh:
                json.dump(cal.fitted_target(target).to_dict(), fh)
        except OSError as e:
            raise UsageError(f"cannot write the target to {args.target_out}: {e.strerror}") from None
    for why in cal.warnings:  # (also in the camera file, which nobody reads for them)
        print(f"circlepose: warning: {why}", file=sys.stderr)
    out = cal.to_dict()
    out["images_used"] = [readable[i] for i in cal.used]
    skipped = {readable[int(i)]: why for i, why in out["images_skipped"].items()}
    for path, why in skipped.items():  # (the unreadable ones are said above; these were only in the JSON)
        print(f"circlepose: warning: {path} left out: {why}", file=sys.stderr)
    out["images_skipped"] = {**skipped, **unreadable}
    return out


def cmd_demo(args):
    from .demo import run_demo

    if args.quick and args.overlay is not None:
        raise UsageError("--overlay pictures the Section V-B replica, which --quick skips")
    if args.no_overlay and args.overlay is not None:  # (--overlay was ignored)
        raise UsageError("give --overlay OUT.png or --no-overlay, not both")
    overlay = None if args.no_overlay or args.quick else args.overlay or DEMO_OVERLAY
    _picture_path(overlay, folder_made=True)  # (`run_demo` makes its folder: demo-out/ on a fresh clone)
    try:
        return run_demo(as_json=args.json, overlay_path=overlay, experiment=not args.quick)
    except OSError as e:  # (the picture's folder cannot be made or written)
        raise UsageError(f"cannot write the picture {overlay}: {e.strerror or e}") from None


DEMO_OVERLAY = "demo-out/overlay.png"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="circlepose", description="3-D location of circular features and spheres "
                "(Safaee-Rad et al., IEEE T-RA 1992). Conventions: docs/conventions.md.")
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    def common(sp, conic_name="--conic", required=True):
        sp.add_argument(conic_name, nargs=6, type=_number, metavar=("A", "B", "C", "D", "E", "F"),
                        required=required, help="image-plane conic A x^2 + B xy + C y^2 + D x + E y + F = 0")
        sp.add_argument("--out", metavar="FILE", help="write the JSON here instead of stdout")

    sp = sub.add_parser("pose", help="circle pose from its image conic and known radius (seed Sec. III)")
    common(sp, required=False)
    sp.add_argument("--conics", metavar="FILE.csv", help=CONICS_HELP)
    sp.add_argument("--focal", type=_positive("focal"), required=True, help="effective focal length (image plane z = f)")
    sp.add_argument("--radius", type=_positive("radius"), required=True, help="circle radius")
    sp.set_defaults(func=cmd_pose)

    sp = sub.add_parser("sphere", help="sphere centre from its image conic and known radius (seed Sec. IV)")
    common(sp, required=False)
    sp.add_argument("--conics", metavar="FILE.csv", help=CONICS_HELP)
    sp.add_argument("--focal", type=_positive("focal"), required=True)
    sp.add_argument("--radius", type=_positive("radius"), required=True)
    sp.set_defaults(func=cmd_sphere)

    sp = sub.add_parser("pose2", help="unknown radius from two views, camera moved H along +z (seed Sec. III-B-2)")
    common(sp, "--conic1")
    sp.add_argument("--conic2", nargs=6, type=_number, metavar=("A", "B", "C", "D", "E", "F"), required=True)
    sp.add_argument("--focal", type=_positive("focal"), required=True)
    sp.add_argument("--shift", type=_number, required=True, help="camera displacement along its +z between the views")
    sp.set_defaults(func=cmd_pose2)

    sp = sub.add_parser("ellipses", help="the image stage: subpixel ellipses of circular features in an image")
    sp.add_argument("image", metavar="IMAGE", nargs="+",
                    help="one image, or several: then {\"results\": [...]}, one per image, and --overlay is a DIR")
    sp.add_argument("--camera", metavar="CAM.json", help="undistort edge points and add conic_image (image plane)")
    sp.add_argument("--edges", choices=("gradient", "moment"), default="gradient",
                    help="subpixel edge detector: gradient maxima (default) or the seed's moment-preserving one")
    sp.add_argument("--gamma", type=_positive("gamma"), help=GAMMA_HELP)
    sp.add_argument("--refine", choices=("grey", "none"), default="grey",
                    help="fit the ellipse to the grey levels (default; most accurate) or stop at the edge fit")
    sp.add_argument("--format", choices=("json", "csv"), default="json",
                    help="csv: one row per ellipse (its warning or error in 'note'), several images' with an "
                    "image column")
    sp.add_argument("--out", metavar="FILE", help="write the JSON here instead of stdout")
    sp.add_argument("--overlay", metavar="OUT.png",
                    help="draw the fitted ellipses, their centres and indices (several images: a directory)")
    sp.add_argument("--threads", type=_threads, default=1, metavar="N", help=THREADS_HELP)
    _detection_args(sp)
    sp.set_defaults(func=cmd_ellipses)

    sp = sub.add_parser("locate", help="every circle's (or sphere's) 3-D pose in an image (the seed's whole system)")
    sp.add_argument("image", metavar="IMAGE", nargs="+",
                    help="one image, or several: then {\"results\": [...]}, one per image (CSV: an image column), "
                         "and --overlay is a DIR")
    sp.add_argument("--camera", metavar="CAM.json", required=True)
    sp.add_argument("--radius", type=_positive("radius"),
                    help="circle (or sphere) radius, in the world's unit; with --target, that of the circles the "
                         "target does not have")
    sp.add_argument("--coplanar", action="store_true", help="all circles on one plane: resolves the two-fold ambiguity")
    sp.add_argument("--target", metavar="T.json",
                    help="the circles' known layout: ids, solutions and the target's pose (or circles about one "
                         "centre: a washer's, a rim's or a ring marker's edges)")
    sp.add_argument("--handedness", choices=("front", "back"),
                    help="with --target: its +z points toward the camera (front, as calibrate images has it) or "
                         "away (back, default)")
    sp.add_argument("--second", metavar="IMAGE2", help="a second image, camera moved --shift along its +z")
    sp.add_argument("--shift", type=_number, metavar="H")
    sp.add_argument("--sphere", action="store_true", help="locate spheres of --radius instead of circles")
    sp.add_argument("--gamma", type=_positive("gamma"), help=GAMMA_HELP)
    sp.add_argument("--overlay", metavar="OUT.png", help="draw what was found (several images: a directory)")
    sp.add_argument("--format", choices=("json", "csv"), default="json")
    sp.add_argument("--out", metavar="FILE", help="write the result here instead of stdout")
    sp.add_argument("--threads", type=_threads, default=1, metavar="N", help=THREADS_HELP)
    _detection_args(sp)
    sp.set_defaults(func=cmd_locate)

    sp = sub.add_parser("simulate", help="render a synthetic image of circles and spheres, with its ground truth")
    sp.add_argument("scene", metavar="SCENE.json", help="camera, target, pose, levels, blur and noise (the keys: "
                    "'python -m pydoc circlepose.simulate'; an example: examples/seed-plate-scene.json)")
    sp.add_argument("--out", metavar="IMAGE.png", required=True,
                    help="the image; the truth goes to IMAGE.truth.json beside it")
    sp.set_defaults(func=cmd_simulate, _out_is_image=True)

    sp = sub.add_parser("calibrate", help="camera calibration")
    csub = sp.add_subparsers(dest="calibration", parser_class=_Parser, metavar="METHOD", required=True)
    cp = csub.add_parser("tsai", help="Tsai's mono-view calibration from 'xw yw zw Xf Yf' points (Willson's format)"
                         " or from one image of a dot target (flat or folded)")
    cp.add_argument("points", metavar="POINTS.txt", nargs="?")
    cp.add_argument("--image", metavar="IMAGE", help="an image of the target instead of POINTS.txt (needs --target)")
    cp.add_argument("--target", metavar="T.json", help="the target's dots (DESIGN.md target file, normals per plane)")
    cp.add_argument("--sensor", metavar="SENSOR.json", required=True,
                    help="width, height, dx, dy, Ncx, Nfx (optional Cx, Cy nominal centre; sx for coplanar)")
    cp.add_argument("--gamma", type=_positive("gamma"),
                    help="with --image: the image's tone curve, light = (stored / top)^gamma (default 1, linear)")
    cp.add_argument("--fit-plates", action="store_true",
                    help="with --image: a folded target's fold is not known; fit each plate's pose (but the one of the "
                         "target's first dot) with the camera, and print the corrections as \"plates\"")
    cp.add_argument("--overlay", metavar="OUT.png",
                    help="with --image: draw the dots, their ids, the calibrated projections and the residuals")
    cp.add_argument("--method", choices=("auto", "noncoplanar", "coplanar"), default="auto",
                    help="auto: coplanar when the points are on a plane (default)")
    cp.add_argument("--out", metavar="FILE", help="write the camera file here instead of stdout")
    cp.set_defaults(func=cmd_calibrate_tsai)
    cp = csub.add_parser("images", help="multi-view calibration from photographs of a planar circle grid")
    cp.add_argument("images", metavar="IMAGE", nargs="+")
    cp.add_argument("--target", metavar="T.json", required=True,
                    help="the grid (DESIGN.md target file, JSON or YAML, or HALCON's plate .descr)")
    cp.add_argument("--gamma", type=_gamma, default=1.0,
                    help="the images' tone curve (light = (stored / top)^gamma; default 1, linear), or 'fit': "
                         "estimated from the dots' known size and written to the camera file")
    cp.add_argument("--handedness", choices=("front", "back"), default="front",
                    help="the target's +z points toward the camera (front, default) or away")
    lens = cp.add_argument_group("distortion terms beyond k1, k2, p1, p2, k3 (OpenCV's CALIB_* flags)")
    lens.add_argument("--rational", action="store_true", help="also k4, k5, k6 (CALIB_RATIONAL_MODEL)")
    lens.add_argument("--thin-prism", action="store_true", help="also s1-s4 (CALIB_THIN_PRISM_MODEL)")
    lens.add_argument("--tilted", action="store_true",
                      help="also the sensor's tilt tau_x, tau_y (CALIB_TILTED_MODEL; it trades off against the "
                           "principal point: on the rct photographs it moves cy by 62 px)")
    cp.add_argument("--target-shear", action="store_true",
                    help="also fit the printed grid's skew (columns leaning by atan(shear); a printer feeding "
                         "the paper askew); written as 'target_shear'")
    cp.add_argument("--target-warp", action="store_true",
                    help="also fit the card's bow, z = warp_x (1 - xn^2) + warp_y (1 - yn^2) across the grid "
                         "(mrcal's calobject_warp); written as 'target_warp_x', 'target_warp_y' (target units)")
    cp.add_argument("--target-dots", action="store_true",
                    help="also fit each dot's position (in 3-D, from every image, whichever dots it shows; "
                         "the gauge of OpenCV's release-object method); holds the skew and bow, so it goes alone; "
                         "written as 'target_dots_moved', their RMS distance from the file's (target units)")
    cp.add_argument("--target-out", metavar="T.json",
                    help="write the target with its fitted shape (--target-shear, --target-warp, --target-dots) "
                         "here, for locate")
    cp.add_argument("--overlay", metavar="DIR",
                    help="write IMAGE.overlay.png per image used: dots, projections, residuals x50; with "
                         "--target-dots also card.png, how the fitted card departs from the file's grid")
    cp.add_argument("--out", metavar="FILE", help="write the camera file here instead of stdout")
    cp.add_argument("--threads", type=_threads, default=1, metavar="N",
                    help="fit this many images' dots at once (0: one per CPU core; default 1); the results are "
                         "the same")
    cp.set_defaults(func=cmd_calibrate_images)

    sp = sub.add_parser("demo", help="the seed's examples computed live beside its printed values")
    sp.add_argument("--json", action="store_true", help="print JSON instead of tables")
    sp.add_argument("--overlay", metavar="OUT.png",
                    help=f"where to save the picture of the located holes (default {DEMO_OVERLAY})")
    sp.add_argument("--no-overlay", action="store_true", help="save no picture")
    sp.add_argument("--quick", action="store_true", help="only the Section V-A examples (skip the V-B replica)")
    sp.add_argument("--out", metavar="FILE", help="write the output here instead of stdout")
    sp.set_defaults(func=cmd_demo)
    return p


def _emit(result, out_path):
    # (A NaN is a bug, not an answer: a traceback, where Python's "NaN" would be JSON that strict parsers refuse.)
    text = result if isinstance(result, str) else json.dumps(result, indent=2, allow_nan=False)
    if out_path:
        try:
            with open(out_path, "w") as fh:
                fh.write(text + "\n")
        except OSError as e:
            raise UsageError(f"cannot write {out_path}: {e.strerror}") from None
    else:
        sys.stdout.write(text + "\n")


COMPILE_NOTICE = ("circlepose: compiling its kernels for this machine, once (a minute or two; "
                  "later runs start at once) ...")


def say_when_compiling(stream=None):
    """On a terminal, one line on ``stream`` (stderr) when numba starts compiling: the first run after an
    install compiles the image stage for a minute or more (numba's cache in ``__pycache__`` serves later
    runs), and a silent minute looks like a hang. numba's ``numba:compile`` event fires only on a cache
    miss. Returns the registered listener (None off a terminal: pipes stay clean, as with progress)."""
    stream = stream or sys.stderr
    if not stream.isatty():
        return None
    from numba.core import event

    class Notice(event.Listener):
        said = False

        def on_start(self, ev):
            if not self.said:
                self.said = True
                print(COMPILE_NOTICE, file=stream, flush=True)

        def on_end(self, ev):
            pass

    notice = Notice()
    event.register("numba:compile", notice)
    return notice


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.version:
            from . import __version__

            print(__version__)
            return 0
        if args.command is None:
            raise UsageError("no command given (see 'circlepose --help')")
        for out in filter(None, (getattr(args, "out", None), getattr(args, "target_out", None))):
            folder = os.path.dirname(os.path.abspath(out))
            if not os.path.isdir(folder):  # (it was refused after the work, a calibration's minutes in)
                raise UsageError(f"cannot write {out}: no folder {folder}")
            if os.path.isdir(out):
                raise UsageError(f"cannot write {out}: it is a folder")
        notice = say_when_compiling()
        try:
            result = args.func(args)
        finally:
            if notice is not None:
                from numba.core import event

                event.unregister("numba:compile", notice)
        # simulate's --out names the image it wrote; its summary goes to stdout.
        _emit(result, None if getattr(args, "_out_is_image", False) else getattr(args, "out", None))
        return EXIT_BAD_INPUT if getattr(args, "_failed", False) else 0  # (`_each_image`, `cmd_calibrate_images`)
    except UsageError as e:
        print(f"circlepose: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
