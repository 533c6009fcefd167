"""Camera files: DESIGN.md JSON both ways, OpenCV FileStorage YAML/XML/JSON, ROS camera_info, HALCON, errors."""

import json
import re

import numpy as np
import pytest

from circlepose.camera import DivisionCamera, OpenCVCamera, TsaiCamera
from circlepose.camera_file import CameraFileError, as_camera, camera_from_dict, load_camera, save_camera
from tests.scenes import HALCON_SEED_LIKE, halcon_cam_par

DESIGN_EXAMPLE = {"model": "tsai", "width": 640, "height": 480, "f": 25.0, "kappa1": 4e-4, "sx": 1.02, "Cx": 320.0,
                  "Cy": 240.0, "dx": 0.017255, "dy": 0.013415, "Ncx": 510, "Nfx": 640,
                  "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "T": [0, 0, 0]}

OPENCV_YAML = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 6.0e+02, 0., 3.2e+02, 0., 6.1e+02, 2.4e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.3, 0.12, 1.0e-03, -5.0e-04, -0.02 ]
avg_reprojection_error: 0.2
"""

ROS_YAML = """image_width: 1280
image_height: 720
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [900.1, 0, 640.2, 0, 901.3, 360.4, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.01, -0.02, 0.001, 0.002, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def test_design_json_round_trip(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps(DESIGN_EXAMPLE))
    cam = load_camera(p)
    assert isinstance(cam, TsaiCamera) and cam.f == 25.0 and cam.Ncx == 510
    q = tmp_path / "out.json"
    save_camera(cam, q, rms_px=0.1)
    again = json.loads(q.read_text())
    assert again["rms_px"] == 0.1
    assert load_camera(q).to_dict() == cam.to_dict()


def test_opencv_json_round_trip(tmp_path):
    cam = OpenCVCamera(K=[[500, 0, 300], [0, 505, 200], [0, 0, 1]], dist=[0.1, 0, 0, 0, 0], T=[1, 2, 3])
    p = tmp_path / "c.json"
    save_camera(cam, p)
    back = load_camera(p)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.T, [1, 2, 3])


def test_gamma_optional_and_round_trips(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(DESIGN_EXAMPLE))
    assert load_camera(p).gamma == 1.0 and "gamma" not in load_camera(p).to_dict()  # linear: not written
    p.write_text(json.dumps({**DESIGN_EXAMPLE, "gamma": 2.2}))
    q = tmp_path / "out.json"
    save_camera(load_camera(p), q)
    assert json.loads(q.read_text())["gamma"] == 2.2 and load_camera(q).gamma == 2.2


def test_pose_optional(tmp_path):
    d = {k: v for k, v in DESIGN_EXAMPLE.items() if k not in ("R", "T")}
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    cam = load_camera(p)
    np.testing.assert_array_equal(cam.R, np.eye(3))


def test_a_rotation_vector_is_opencvs_rvec():
    import cv2

    rvec = [0.3, -1.2, 2.0]
    cam = camera_from_dict({**DESIGN_EXAMPLE, "R": rvec})
    np.testing.assert_allclose(cam.R, cv2.Rodrigues(np.array(rvec))[0], atol=1e-15)
    with pytest.raises(CameraFileError, match="'R' must have 9 numbers"):
        camera_from_dict({**DESIGN_EXAMPLE, "R": [1, 2, 3, 4]})


def test_as_camera_takes_a_camera_its_dict_or_its_path(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(DESIGN_EXAMPLE))
    cam = load_camera(p)
    assert as_camera(cam) is cam
    for given in (DESIGN_EXAMPLE, p, str(p)):
        assert as_camera(given).to_dict() == cam.to_dict()
    with pytest.raises(TypeError, match="camera must be"):
        as_camera(np.eye(3))
    with pytest.raises(CameraFileError, match="missing key"):
        as_camera({"model": "tsai"})


def test_opencv_filestorage_yaml(tmp_path):
    p = tmp_path / "c.yml"
    p.write_text(OPENCV_YAML)
    cam = load_camera(p)
    assert isinstance(cam, OpenCVCamera) and cam.K[0, 0] == 600 and cam.dist[0] == -0.3
    assert (cam.width, cam.height) == (640, 480)


def test_opencv_filestorage_json(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"opencv_storage": {
        "image_width": 640, "image_height": 480,
        "camera_matrix": {"type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d",
                          "data": [600, 0, 320, 0, 610, 240, 0, 0, 1]},
        "distortion_coefficients": {"type_id": "opencv-matrix", "rows": 5, "cols": 1, "dt": "d",
                                    "data": [0.1, 0, 0, 0, 0]}}}))
    assert load_camera(p).dist[0] == 0.1


K_WRITTEN = np.array([[612.5, 0, 318.25], [0, 611.75, 243.5], [0, 0, 1]])
D_WRITTEN = np.array([[-0.2875, 0.0921, 1.25e-3, -6.5e-4, 0.0137]])


@pytest.mark.parametrize("ext", ["yml", "xml", "json"])
@pytest.mark.parametrize("layout", ["sample", "interactive"])
def test_files_that_opencv_itself_writes(tmp_path, ext, layout):
    """What ``cv::FileStorage`` writes after ``calibrateCamera``, in each of its formats, by OpenCV itself:
    the calibration sample's ``out_camera_data.xml``, and opencv_interactive-calibration's layout
    (``cameraResolution``, a cv::Size; ``cameraMatrix``, ``dist_coeffs``: it was "unknown camera model None")."""
    import cv2

    p = str(tmp_path / f"camera.{ext}")
    fs = cv2.FileStorage(p, cv2.FILE_STORAGE_WRITE)
    if layout == "sample":
        items = (("image_width", 640), ("image_height", 480), ("camera_matrix", K_WRITTEN),
                 ("distortion_coefficients", D_WRITTEN))
    else:
        fs.startWriteStruct("cameraResolution", cv2.FileNode_SEQ | cv2.FileNode_FLOW)  # (as C++ writes a cv::Size)
        fs.write("", 640)
        fs.write("", 480)
        fs.endWriteStruct()
        items = (("cameraMatrix", K_WRITTEN), ("dist_coeffs", D_WRITTEN))
    for key, value in (*items, ("avg_reprojection_error", 0.21)):
        fs.write(key, value)
    fs.release()
    cam = load_camera(p)
    assert isinstance(cam, OpenCVCamera) and (cam.width, cam.height) == (640, 480)
    np.testing.assert_array_equal(cam.K, K_WRITTEN)
    np.testing.assert_array_equal(cam.dist, D_WRITTEN.ravel())


def test_no_distortion_terms_is_no_distortion(tmp_path):
    # ROS's D: [] (simulators, rectified cameras); OpenCV takes an empty distCoeffs the same way.
    p = tmp_path / "ost.yaml"
    p.write_text(ROS_YAML.replace("cols: 5", "cols: 0").replace("[0.01, -0.02, 0.001, 0.002, 0]", "[]"))
    cam = load_camera(p)
    assert cam.dist.tolist() == [0.0] * 5 and cam.distortion_free


def test_ros_camera_info(tmp_path):
    p = tmp_path / "ost.yaml"
    p.write_text(ROS_YAML)
    cam = load_camera(p)
    assert cam.width == 1280 and cam.K[1, 2] == 360.4 and cam.dist[3] == 0.002


def test_opencv_rational_and_tilted_files(tmp_path):
    """OpenCV's 8- and 14-term distortion vectors load whole (ROS's rational_polynomial has 8)."""
    p = tmp_path / "ost.yaml"
    p.write_text(ROS_YAML.replace("plumb_bob", "rational_polynomial").replace("cols: 5", "cols: 8")
                 .replace("[0.01, -0.02, 0.001, 0.002, 0]", "[0.01, -0.02, 0.001, 0.002, 0, 0.3, -0.1, 0.02]"))
    assert load_camera(p).dist.tolist() == [0.01, -0.02, 0.001, 0.002, 0, 0.3, -0.1, 0.02]
    dist = [0.1, 0, 0, 0, 0, 0.01, 0, 0, 1e-3, 0, 0, 0, 0.02, -0.01]
    cam = OpenCVCamera(K=[[500, 0, 300], [0, 505, 200], [0, 0, 1]], dist=dist)
    save_camera(cam, tmp_path / "c.json")
    again = load_camera(tmp_path / "c.json")
    assert again.to_dict() == cam.to_dict() and json.loads((tmp_path / "c.json").read_text())["dist"] == dist


BAD = [
    ({**DESIGN_EXAMPLE, "f": -1}, "f must be > 0"),
    ({**DESIGN_EXAMPLE, "f": "25"}, "'f' must be a number"),
    ({k: v for k, v in DESIGN_EXAMPLE.items() if k != "kappa1"}, "missing key 'kappa1'"),
    ({**DESIGN_EXAMPLE, "R": [[1, 0], [0, 1]]}, "'R' must have 9 numbers"),
    ({**DESIGN_EXAMPLE, "R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "not a rotation"),
    ({**DESIGN_EXAMPLE, "T": [0, 0, "x"]}, "'T' must be numbers"),
    ({**DESIGN_EXAMPLE, "width": 0}, "width"),
    ({k: v for k, v in DESIGN_EXAMPLE.items() if k != "height"}, r"missing key 'height' \(or 'image_height'\)"),
    ({**DESIGN_EXAMPLE, "gamma": 0}, "gamma must be a positive number"),
    ({**DESIGN_EXAMPLE, "gamma": "srgb"}, "gamma must be a positive number"),
    ({**DESIGN_EXAMPLE, "model": "fisheye"}, "unknown camera model"),
    ({"model": "opencv", "width": 640, "height": 480, "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "missing key 'dist'"),
    ([1, 2, 3], "mapping"),
    ({"model": "opencv", "width": 640, "height": 480, "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "dist": [0] * 6},
     "has 6 terms; OpenCV's models have 4, 5, 8, 12 or 14"),
    # An optional key in other letters was ignored: the camera at the world's origin, or the default gamma.
    ({**{k: v for k, v in DESIGN_EXAMPLE.items() if k != "T"}, "t": [0, 0, 500]}, "key 't' should be 'T'"),
    ({**DESIGN_EXAMPLE, "gama": 2.2}, "key 'gama' should be 'gamma'"),
    ({**{k: v for k, v in DESIGN_EXAMPLE.items() if k != "Cx"}, "cx": 320}, "key 'cx' should be 'Cx'"),
]


def test_halcons_camera_parameter_file(tmp_path):
    p = tmp_path / "campar.dat"
    p.write_text(halcon_cam_par())
    cam = load_camera(p)
    assert isinstance(cam, DivisionCamera) and (cam.width, cam.height) == (640, 480)
    assert [cam.Focus, cam.Kappa, cam.Sx, cam.Sy, cam.Cx, cam.Cy] == [HALCON_SEED_LIKE[k] for k in
                                                                     ("Focus", "Kappa", "Sx", "Sy", "Cx", "Cy")]
    q = tmp_path / "cam.json"  # and as circlepose's JSON, both ways
    save_camera(cam, q)
    assert json.loads(q.read_text())["model"] == "halcon_division" and load_camera(q).to_dict() == cam.to_dict()


@pytest.mark.parametrize("params,msg", [
    ({"Poly1": 0.1}, "Poly1 is HALCON's parameter of the polynomial model"),
    ({"Magnification": 0.5}, "telecentric"), ({"Tilt": 0.0}, "tilt lens"), ({"Vx": 0.0}, "line-scan"),
    ({"Focus": 0}, "Focus 0 is HALCON's telecentric lens"), ({"Kappa": "x"}, "line 10: Kappa must be a number"),
    ({"Speed": 1}, "unknown HALCON camera parameter 'Speed'"),
    ({"Type": '"area_scan_polynomial"'}, "camera type 'area_scan_polynomial' is not read"),
    ({"Sx": -1e-5}, "Sx must be > 0"),
])
def test_halcons_other_models_and_bad_files_are_refused(tmp_path, params, msg):
    p = tmp_path / "campar.dat"
    p.write_text(halcon_cam_par(**params))
    with pytest.raises(CameraFileError, match=f"camera file {re.escape(str(p))}: .*{msg}"):
        load_camera(p)


def test_a_halcon_file_missing_parameters_says_which(tmp_path):
    p = tmp_path / "campar.dat"
    p.write_text("\n".join(line for line in halcon_cam_par().splitlines() if not line.startswith(("Kappa", "Cy"))))
    with pytest.raises(CameraFileError, match="missing HALCON camera parameters Kappa, Cy"):
        load_camera(p)


def test_the_models_name_in_any_case():
    assert camera_from_dict({**DESIGN_EXAMPLE, "model": "Tsai"}).to_dict() == camera_from_dict(DESIGN_EXAMPLE).to_dict()


@pytest.mark.parametrize("d,msg", BAD)
def test_bad_files(tmp_path, d, msg):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CameraFileError, match=msg):
        load_camera(p)


@pytest.mark.parametrize("text,msg", [("<?xml version='1.0'?><calibration/>", "not <opencv_storage>"),
                                      ("<?xml version='1.0'?><opencv_storage><camera_matrix",
                                       "not valid JSON, YAML or XML")])
def test_bad_xml(tmp_path, text, msg):
    p = tmp_path / "c.xml"
    p.write_text(text)
    with pytest.raises(CameraFileError, match=msg):
        load_camera(p)


def test_nan_and_unreadable(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(DESIGN_EXAMPLE).replace('"f": 25.0', '"f": NaN'))
    with pytest.raises(CameraFileError, match="finite"):
        load_camera(p)
    p.write_text("{not json")
    with pytest.raises(CameraFileError, match="not valid JSON"):
        load_camera(p)
    with pytest.raises(CameraFileError, match="cannot read"):
        load_camera(tmp_path / "missing.json")
