"""The command line: DESIGN.md's contract, and one error line with exit 2 for bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from circlepose import seed
from circlepose.cli import main


def run(*args, stdin=None):
    p = subprocess.run([sys.executable, "-m", "circlepose", *args], capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


def conic_args(c):
    return [repr(float(x)) for x in c]


def test_pose(capsys):
    assert main(["pose", "--conic", *conic_args(seed.PRINTED_CONIC1), "--focal", "1", "--radius", "4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["solutions"]) == 2
    centers = np.array([s["center"] for s in out["solutions"]])
    assert np.min(np.linalg.norm(centers - seed.PRINTED_CENTER1, axis=1)) < 2e-3
    assert set(out["solutions"][0]) == {"center", "normal"}


def test_pose_batch_csv(tmp_path, capsys):
    f = tmp_path / "c.csv"
    f.write_text("A,B,C,D,E,F\n" + ",".join(map(str, seed.PRINTED_CONIC1)) + "\n1,0,-1,0,0,-1\n1,2,x,4,5,6\n1,2\n"
                 + "1,0,1,0,0,-0.01\n")
    assert main(["pose", "--conics", str(f), "--focal", "1", "--radius", "4"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out)["results"]
    assert len(res) == 5
    # one row's result a line (json's indented output, its pure-Python encoder, was 70% of a long batch)
    assert [json.loads(line.strip().rstrip(",")) for line in out.splitlines()[2:-2]] == res
    assert len(res[0]["solutions"]) == 2
    assert "not an ellipse" in res[1]["error"]
    assert "line 4" in res[2]["error"] and "line 5" in res[3]["error"]
    assert len(res[4]["solutions"]) == 1  # head-on


def test_sphere(capsys):
    assert main(["sphere", "--conic", *conic_args(seed.PRINTED_SPHERE_CONIC), "--focal", "3", "--radius", "5"]) == 0
    np.testing.assert_allclose(json.loads(capsys.readouterr().out)["center"], [20, 25, 30], atol=1e-9)


def test_sphere_batch_csv(tmp_path, capsys):
    # As `pose --conics`: one result a row, in order, a bad row's error in its place.
    f = tmp_path / "s.csv"
    f.write_text("A,B,C,D,E,F\n" + ",".join(map(str, seed.PRINTED_SPHERE_CONIC)) + "\n1,0,-1,0,0,-1\n1,2\n"
                 + ",".join(map(str, seed.PRINTED_SPHERE_CONIC)) + "\n")
    assert main(["sphere", "--conics", str(f), "--focal", "3", "--radius", "5"]) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    assert len(res) == 4 and "not an ellipse" in res[1]["error"] and "line 4" in res[2]["error"]
    for r in (res[0], res[3]):
        np.testing.assert_allclose(r["center"], [20, 25, 30], atol=1e-9)
    assert main(["sphere", "--focal", "3", "--radius", "5"]) == 2
    assert "give --conic A B C D E F or --conics FILE.csv" in capsys.readouterr().err


def test_pose2(capsys, tmp_path):
    out = tmp_path / "o.json"
    assert main(["pose2", "--conic1", *conic_args(seed.PRINTED_CONIC1), "--conic2", *conic_args(seed.PRINTED_CONIC2),
                 "--focal", "1", "--shift", "20", "--out", str(out)]) == 0
    assert capsys.readouterr().out == ""
    r = json.loads(out.read_text())
    assert round(r["radius"], 3) == 4.0
    np.testing.assert_allclose(r["center"], seed.PRINTED_CENTER2, atol=1.5e-3)
    assert {"radius", "center", "normal"} <= set(r)


def test_negative_numbers_in_scientific_notation_are_numbers(capsys):
    """As numpy prints them: argparse alone takes "-1e0" for an option ("expected 6 arguments")."""
    assert main(["pose", "--conic", "1", "0", "1", "0", "0", "-1e0", "--focal", "1", "--radius", "1"]) == 0
    sci = json.loads(capsys.readouterr().out)
    assert main(["pose", "--conic", "1", "0", "1", "0", "0", "-1", "--focal", "1", "--radius", "1"]) == 0
    assert sci == json.loads(capsys.readouterr().out)
    assert main(["pose2", "--conic1", *conic_args(seed.PRINTED_CONIC1), "--conic2", *conic_args(seed.PRINTED_CONIC2),
                 "--focal", "1", "--shift", "-2E+1"]) == 2  # (a number: the motion's direction is what is wrong)
    assert "no common circle" in capsys.readouterr().err


def test_demo_runs(tmp_path):
    ov = tmp_path / "demo-out" / "ov.png"  # (the demo makes its picture's folder: demo-out/ on a fresh clone)
    code, out, err = run("demo", "--overlay", str(ov))
    assert code == 0, err
    assert "274.281" in out and "43.875" in out and "(20.000, 25.000, 30.000)" in out
    assert "TABLE I" in out and "TABLE II" in out and ov.exists()


BAD = [
    ["pose", "--conic", "1", "0", "-1", "0", "0", "-1", "--focal", "1", "--radius", "1"],  # hyperbola
    ["pose", "--conic", "1", "0", "1", "0", "0", "1", "--focal", "1", "--radius", "1"],  # imaginary
    ["pose", "--conic", "1", "0", "1", "nan", "0", "-1", "--focal", "1", "--radius", "1"],
    ["pose", "--conic", "1", "0", "1", "0", "0", "-1", "--focal", "0", "--radius", "1"],
    ["pose", "--conic", "1", "0", "1", "0", "0", "-1", "--focal", "1", "--radius", "-1"],
    ["pose", "--conic", "1", "0", "1", "0", "0", "--focal", "1", "--radius", "1"],  # 5 numbers
    ["pose", "--focal", "1", "--radius", "1"],
    ["pose", "--conics", "/nonexistent.csv", "--focal", "1", "--radius", "1"],
    ["sphere", "--conic", "1", "0", "-1", "0", "0", "-1", "--focal", "1", "--radius", "1"],
    ["pose2", "--conic1", "1", "0", "1", "0", "0", "-1", "--conic2", "1", "0", "1", "0", "0", "-1",
     "--focal", "1", "--shift", "0"],
    ["nosuchcommand"],
    [],
]


@pytest.mark.parametrize("args", BAD, ids=[" ".join(a[:1] + a[-4:]) for a in BAD])
def test_bad_input_one_line_exit_2(args, capsys):
    assert main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("circlepose: error:"), captured.err


def test_a_picture_that_cannot_be_written_is_refused_before_the_work(tmp_path, capsys):
    import cv2

    img = tmp_path / "x.png"
    cv2.imwrite(str(img), np.full((60, 80), 200, np.uint8))
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"model": "opencv", "width": 80, "height": 60, "K": [[100, 0, 40], [0, 100, 30], [0, 0, 1]],
                               "dist": [0, 0, 0, 0, 0]}))
    for args in (["ellipses", str(img), "--overlay", str(tmp_path / "o.foo")],
                 ["locate", str(img), "--camera", str(cam), "--radius", "1", "--overlay", str(tmp_path / "o.foo")],
                 ["demo", "--overlay", str(tmp_path / "o.foo")],  # (the replica takes 20 s: refused first)
                 ["demo", "--quick", "--overlay", str(tmp_path / "o.png")],  # (--quick draws nothing)
                 ["demo", "--no-overlay", "--overlay", str(tmp_path / "o.png")],  # (--overlay was ignored)
                 ["locate", str(img), "--camera", str(cam), "--radius", "1", "--second", str(img), "--shift", "0"],
                 ["ellipses", str(img), "--overlay", str(tmp_path / "no" / "o.png")],  # (was "cannot write", after)
                 ["ellipses", str(img), "--out", str(tmp_path / "no" / "o.json")],
                 ["ellipses", str(img), "--out", str(tmp_path)]):
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and ("no picture format" in err or "--quick" in err
                                                       or "must not be 0" in err or "no folder" in err
                                                       or "it is a folder" in err or "not both" in err), err
    assert not list(tmp_path.glob("o.*"))


def test_the_blob_detections_limits_on_the_command_line(tmp_path, capsys):
    """Blobs touching the border are left out "unless asked": the command line could not ask."""
    import cv2

    img = np.full((120, 160), 210, np.uint8)
    for (u, v), r in (((3, 60), 12), ((50, 60), 3), ((100, 60), 14)):  # cut by the border, small (28 px), big
        cv2.circle(img, (u, v), r, 30, -1, lineType=cv2.LINE_AA)
    path = tmp_path / "blobs.png"
    cv2.imwrite(str(path), cv2.GaussianBlur(img, (0, 0), 0.8))

    def centres(*extra):
        assert main(["ellipses", str(path), "--polarity", "dark", *extra]) == 0
        return sorted(round(e["center"][0]) for e in json.loads(capsys.readouterr().out)["ellipses"] if "center" in e)

    assert centres() == [50, 100]
    assert centres("--include-border") == [3, 50, 100]
    assert centres("--min-area", "100") == [100]
    assert centres("--max-area", "100") == [50]
    assert centres("--min-contrast", "250") == []
    for bad, msg in ((["--min-area", "50", "--max-area", "10"], "max-area must be a number >= min-area"),
                     (["--window", "1"], "window must be an integer >= 3"), (["--min-area", "-1"], "min-area")):
        assert main(["ellipses", str(path), *bad]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err


def test_conics_from_a_spreadsheet(tmp_path, capsys):
    """Excel's "CSV UTF-8" starts with a byte-order mark, a European one puts ';' between the values, and a
    table may carry an id: each was "the first line must be the header"."""
    plain = tmp_path / "plain.csv"
    plain.write_text("A,B,C,D,E,F\n1,0,1.2,0.1,0,-1\n")
    assert main(["pose", "--conics", str(plain), "--focal", "1", "--radius", "1"]) == 0
    want = json.loads(capsys.readouterr().out)
    for name, data in (("bom", b"\xef\xbb\xbfA,B,C,D,E,F\r\n1,0,1.2,0.1,0,-1\r\n"),
                       ("semicolons", b"a;b;c;d;e;f\n1;0;1.2;0.1;0;-1\n"),
                       ("id_and_order", b"id,F,E,D,C,B,A\n7,-1,0,0.1,1.2,0,1\n")):
        f = tmp_path / f"{name}.csv"
        f.write_bytes(data)
        assert main(["pose", "--conics", str(f), "--focal", "1", "--radius", "1"]) == 0, name
        assert json.loads(capsys.readouterr().out) == want, name


def test_bad_csv_header(tmp_path, capsys):
    f = tmp_path / "c.csv"
    f.write_text("a,b\n1,2\n")
    assert main(["pose", "--conics", str(f), "--focal", "1", "--radius", "1"]) == 2
    assert "header" in capsys.readouterr().err


def test_console_script_subprocess_error():
    code, out, err = run("pose", "--conic", "1", "0", "-1", "0", "0", "-1", "--focal", "1", "--radius", "1")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_calibrate_tsai_reference(tmp_path, capsys):
    from tests.shared_data import shared_path

    sensor = tmp_path / "sensor.json"
    sensor.write_text(json.dumps({"width": 576, "height": 576, "dx": 0.023, "dy": 0.023, "Ncx": 576, "Nfx": 576,
                                  "Cx": 258, "Cy": 204}))
    out = tmp_path / "cam.json"
    pts = str(shared_path("tsai-noncoplanar-reference/data.txt"))
    assert main(["calibrate", "tsai", pts, "--sensor", str(sensor), "--out", str(out)]) == 0
    cam = json.loads(out.read_text())
    assert cam["model"] == "tsai" and cam["rms_px"] < 0.1 and abs(cam["f"] - 70) < 1
    from circlepose.camera_file import load_camera

    assert abs(load_camera(out).kappa1 + 6e-4) < 1e-4  # the output is a valid camera file


@pytest.mark.parametrize("sensor_text,msg", [("{", "not valid JSON"), ('{"width": 576}', "missing key"),
                                             ('{"width": 576, "height": 576, "dx": -1, "dy": 0.023, "Ncx": 576, '
                                              '"Nfx": 576}', "'dx' must be > 0"),
                                             # (OpenCV's spelling was ignored: the centre the image's)
                                             ('{"width": 576, "height": 576, "dx": 0.023, "dy": 0.023, "Ncx": 576, '
                                              '"Nfx": 576, "cx": 258}', "key 'cx' should be 'Cx'")])
def test_calibrate_tsai_bad_sensor(tmp_path, capsys, sensor_text, msg):
    sensor = tmp_path / "sensor.json"
    sensor.write_text(sensor_text)
    pts = tmp_path / "pts.txt"
    pts.write_text("0 0 0 1 1\n" * 10)
    assert main(["calibrate", "tsai", str(pts), "--sensor", str(sensor)]) == 2
    err = capsys.readouterr().err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_calibrate_tsai_bad_points(tmp_path, capsys):
    sensor = tmp_path / "sensor.json"
    sensor.write_text('{"width": 576, "height": 576, "dx": 0.023, "dy": 0.023, "Ncx": 576, "Nfx": 576}')
    pts = tmp_path / "pts.txt"
    pts.write_text("0 0 0 1 1\n" * 4)
    assert main(["calibrate", "tsai", str(pts), "--sensor", str(sensor)]) == 2
    assert "at least 8" in capsys.readouterr().err


def test_simulate_then_ellipses(tmp_path, capsys):
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"camera": {"model": "opencv", "width": 160, "height": 120,
                                            "K": [[300, 0, 79.5], [0, 300, 59.5], [0, 0, 1]], "dist": [0] * 5},
                                 "target": {"circles": [{"center": [0, 0, 100], "radius": 10}]}}))
    img = tmp_path / "img.png"
    assert main(["simulate", str(scene), "--out", str(img)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["circles"] == 1 and img.exists()
    assert main(["ellipses", str(img)]) == 0
    out = json.loads(capsys.readouterr().out)
    (e,) = out["ellipses"]
    assert {"center", "semi_axes", "angle_deg", "conic_px", "edge_points", "fit_rms_px"} <= set(e)
    np.testing.assert_allclose(e["center"], [79.5, 59.5], atol=0.02)
    np.testing.assert_allclose(e["semi_axes"], [30, 30], atol=0.05)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"model": "opencv", "width": 160, "height": 120,
                               "K": [[300, 0, 79.5], [0, 300, 59.5], [0, 0, 1]], "dist": [0] * 5}))
    assert main(["ellipses", str(img), "--camera", str(cam)]) == 0
    (e,) = json.loads(capsys.readouterr().out)["ellipses"]
    assert "conic_image" in e
    assert main(["ellipses", str(img), "--camera", str(cam), "--format", "csv"]) == 0
    head, row = capsys.readouterr().out.splitlines()
    r = dict(zip(head.split(","), row.split(",")))
    assert [float(r[k]) for k in ("u_ideal", "v_ideal", "a_ideal")] == [*e["ellipse_ideal"]["center"],
                                                                        e["ellipse_ideal"]["semi_axes"][0]]
    # The rendered light is linear: decoding it as gamma 2 grows the dark dot (its edge moves out).
    assert main(["ellipses", str(img), "--gamma", "2"]) == 0
    (g,) = json.loads(capsys.readouterr().out)["ellipses"]
    assert g["semi_axes"][0] > e["semi_axes"][0] + 0.1
    assert main(["ellipses", str(img), "--gamma", "0"]) == 2
    assert "gamma must be a finite number > 0" in capsys.readouterr().err


def test_ellipses_overlay(tmp_path, capsys):
    import cv2

    from circlepose.simulate import render

    scene = {"camera": {"model": "opencv", "width": 160, "height": 120,
                        "K": [[300, 0, 79.5], [0, 300, 59.5], [0, 0, 1]], "dist": [0] * 5},
             "target": {"circles": [{"center": [0, 0, 100], "radius": 10}]}}
    img = tmp_path / "img.png"
    cv2.imwrite(str(img), render(scene)[0])
    ov = tmp_path / "found.png"
    assert main(["ellipses", str(img), "--overlay", str(ov)]) == 0
    capsys.readouterr()
    drawn = cv2.imread(str(ov))
    assert drawn.shape == (120, 160, 3)
    green = (drawn[..., 1] > 150) & (drawn[..., 0] < 100) & (drawn[..., 2] < 100)
    v, u = np.nonzero(green)
    # On the fitted ellipse: 30 px round the centre.
    np.testing.assert_allclose(np.median(np.hypot(u - 79.5, v - 59.5)), 30, atol=1.0)
    assert main(["ellipses", str(img), "--overlay", str(tmp_path / "no-such-dir" / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "cannot write" in err and len(err.strip().splitlines()) == 1


def test_ellipses_and_locate_on_several_images(tmp_path, capsys):
    """Several images: {"results": [...]} in order; a bad one gets its error there and on stderr, the others go
    on, and the exit code is 2; overlays go to a directory; locate's CSV gains an image column."""
    import cv2

    from circlepose.simulate import render

    cam = {"model": "opencv", "width": 160, "height": 120, "K": [[300, 0, 79.5], [0, 300, 59.5], [0, 0, 1]],
           "dist": [0] * 5}
    paths = []
    for k, radius in enumerate((10, 6)):
        img = tmp_path / f"img{k}.png"
        cv2.imwrite(str(img), render({"camera": cam, "target": {"circles": [{"center": [0, 0, 100],
                                                                              "radius": radius}]}})[0])
        paths.append(str(img))
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((120, 160), 90, np.uint8))
    args = [paths[0], str(tmp_path / "missing.png"), paths[1], str(flat)]
    assert main(["ellipses", *args, "--overlay", str(tmp_path / "ov")]) == 2
    out, err = capsys.readouterr()
    res = json.loads(out)["results"]
    assert [r["image"] for r in res] == args
    np.testing.assert_allclose([r["ellipses"][0]["semi_axes"][0] for r in (res[0], res[2])], [30, 18], atol=0.05)
    assert "no such file" in res[1]["error"] and "constant" in res[3]["error"]
    assert len(err.strip().splitlines()) == 2 and "missing.png" in err and "flat.png" in err
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == ["img0.overlay.png", "img1.overlay.png"]
    # The same images one at a time give the same ellipses.
    assert main(["ellipses", paths[1]]) == 0
    assert json.loads(capsys.readouterr().out)["ellipses"] == res[2]["ellipses"]

    # Their CSV: a row per record, the JSON's numbers, an image column; the failed images have no rows.
    assert main(["ellipses", *args, "--format", "csv"]) == 2
    table = [dict(zip(lines[0].split(","), r.split(","))) for lines in [capsys.readouterr()[0].splitlines()]
             for r in lines[1:]]
    assert [r["image"] for r in table] == [args[0], args[2]]
    for r, rec in zip(table, (res[0], res[2])):
        (e,) = rec["ellipses"]
        assert [float(r[k]) for k in ("u", "v", "a", "b")] == [*e["center"], *e["semi_axes"]]
        assert int(r["edge_points"]) == e["edge_points"] and r["note"] == "" and r["u_ideal"] == ""

    cam_path = tmp_path / "cam.json"
    cam_path.write_text(json.dumps(cam))
    assert main(["locate", *paths, "--camera", str(cam_path), "--radius", "10", "--format", "csv"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("image,id,u,v,") and list(dict.fromkeys(r.split(",")[0] for r in lines[1:])) == paths
    assert main(["locate", *paths, "--camera", str(cam_path), "--radius", "10", "--format", "csv",
                 "--threads", "2"]) == 0
    threaded = capsys.readouterr().out.strip().splitlines()
    assert [r.split(",")[:2] for r in threaded] == [r.split(",")[:2] for r in lines]
    np.testing.assert_allclose([[float(x) for x in r.split(",")[2:5]] for r in threaded[1:]],
                               [[float(x) for x in r.split(",")[2:5]] for r in lines[1:]], rtol=1e-9)
    assert main(["locate", *paths, "--camera", str(cam_path), "--radius", "10", "--threads", "-2"]) == 2
    assert "threads must be an integer >= 0" in capsys.readouterr().err
    assert main(["locate", *paths, "--camera", str(cam_path), "--radius", "3", "--second", paths[0],
                 "--shift", "5"]) == 2
    assert "--second goes with one IMAGE" in capsys.readouterr().err


@pytest.mark.parametrize("setup,msg", [("missing", "no such file"), ("corrupt", "corrupt"),
                                       # (a PNG's signature, then rubbish: OpenCV's decoder logs it on stderr)
                                       ("broken_png", "corrupt"), ("badcam", "camera file"),
                                       ("halcon", "Poly1 is HALCON's parameter of the polynomial model"),
                                       ("directory", "not a file"),
                                       # (only the first page was read, and nothing said)
                                       ("pages", "x.tif has 3 pages: give one page a file")])
def test_ellipses_bad_input(tmp_path, capfd, setup, msg):
    img = tmp_path / ("x.tif" if setup == "pages" else "x.png")
    args = ["ellipses", str(img)]
    if setup == "pages":
        import cv2

        cv2.imwritemulti(str(img), [(np.arange(100 * 100) % (k + 100)).reshape(100, 100).astype(np.uint8)
                                    for k in range(3)])
    if setup == "directory":
        img.mkdir()
    if setup == "corrupt":
        img.write_bytes(b"not a png")
    if setup == "broken_png":
        img.write_bytes(b"\x89PNG\r\n\x1a\nrubbish")
    if setup in ("badcam", "halcon"):
        import cv2

        from tests.scenes import halcon_cam_par

        cv2.imwrite(str(img), (np.arange(100 * 100) % 255).reshape(100, 100).astype(np.uint8))
        cam = tmp_path / ("cam.json" if setup == "badcam" else "campar.dat")
        cam.write_text('{"model": "tsai"}' if setup == "badcam" else halcon_cam_par(Poly1=0.1))
        args += ["--camera", str(cam)]
    assert main(args) == 2
    err = capfd.readouterr().err  # (the file descriptor's: OpenCV's own logging included)
    assert msg in err and len(err.strip().splitlines()) == 1


def test_compile_notice_once_on_a_terminal_never_on_a_pipe():
    import io

    import numba
    from numba.core import event

    from circlepose.cli import COMPILE_NOTICE, say_when_compiling

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    assert say_when_compiling(io.StringIO()) is None
    term = Terminal()
    notice = say_when_compiling(term)
    try:
        assert term.getvalue() == ""  # nothing until numba compiles
        numba.njit(lambda x: x + 1)(1)  # fresh functions: not in any cache
        numba.njit(lambda x: x * 2)(1.0)
    finally:
        event.unregister("numba:compile", notice)
    assert term.getvalue() == COMPILE_NOTICE + "\n"
