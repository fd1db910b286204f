"""The vision subcommands of ``fiducial_ins`` (registered in ``fiducial_ins_ros.cli``).

  detect    what the estimator would see in one image: ids, corners, r_C, covariance, rejections
  make-map  write a grid marker map YAML (the format of ``config/markers.yaml``)

Each is one ``add_*`` function (its arguments) and one ``cmd_*`` function (its work), as in
``cli.py``; errors of this package propagate as :class:`FiducialInsError` and ``cli.main``
prints them as one line. No rclpy.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import ConfigError, FiducialInsError

__all__ = ["add_detect", "cmd_detect", "add_make_map", "cmd_make_map", "load_camera_info",
           "format_report", "main"]


# ---- detect -------------------------------------------------------------------------------------
def add_detect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="detect and measure the markers in one image",
                       description="Detect the markers of the map in IMAGE and print what the "
                                   "estimator would receive: per detection its id, corners [px], "
                                   "status, r_C (marker position in the camera frame) [m] and "
                                   "the standard deviations of its covariance; rejections by "
                                   "reason. Optionally draw them into a PNG.")
    p.add_argument("image", help="image file (any format OpenCV reads; converted to 8-bit mono)")
    p.add_argument("--camera-info", required=True,
                   help="camera YAML: camera_calibration layout (camera_matrix, "
                        "distortion_coefficients, image_width, ...) or a CameraInfo-like "
                        "mapping (k, d, width, height, distortion_model)")
    p.add_argument("--markers", required=True, help="marker map YAML (config/markers.yaml layout)")
    p.add_argument("--annotate", metavar="OUT.png", help="write the image with the detections drawn")
    p.set_defaults(func=cmd_detect)


def load_camera_info(path: str | Path):
    """The CameraModel described by a YAML file (either layout of ``add_detect``'s help)."""
    from ..core.config import read_yaml_file
    from .camera import CameraModel

    path = Path(path)
    data = read_yaml_file(path, "camera info")
    if not isinstance(data, dict):
        raise ConfigError(f"camera info {path}: top level must be a mapping")
    try:
        return CameraModel.from_camera_info_dict(data)
    except (TypeError, ValueError, KeyError) as e:
        if isinstance(e, FiducialInsError):
            raise ConfigError(f"camera info {path}: {e}") from None
        raise ConfigError(f"camera info {path}: malformed ({e})") from None


def _read_image(path: str) -> np.ndarray:
    import cv2

    if not Path(path).is_file():
        raise FiducialInsError(f"image {path} does not exist")
    image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FiducialInsError(f"cannot decode image {path} (not an image OpenCV reads)")
    return image


def format_report(report, camera) -> str:
    """The printed text of ``detect``: one block per detection, then the rejections."""
    lines = [f"camera {camera.width}x{camera.height} {camera.distortion_model}; "
             f"{len(report.results)} mapped detection(s), {report.n_accepted} accepted; "
             f"detect {report.detect_ms:.1f} ms, measure {report.measure_ms:.1f} ms"]
    for r in report.results:
        corners = " ".join(f"({u:.2f},{v:.2f})" for u, v in r.corners)
        lines.append(f"id {r.marker_id}: {r.status}")
        lines.append(f"  corners [px] TL TR BR BL: {corners}")
        if r.r_C_iC is not None:
            x, y, z = r.r_C_iC
            lines.append(f"  r_C [m]: {x:.4f} {y:.4f} {z:.4f}   range {np.linalg.norm(r.r_C_iC):.3f} m")
        if r.R_C is not None and np.all(np.isfinite(r.R_C)):
            sig = np.sqrt(np.maximum(np.diag(r.R_C), 0.0)) * 1e3
            d = np.sqrt(np.maximum(np.diag(r.R_C), 1e-30))
            corr = r.R_C / np.outer(d, d)
            lines.append(f"  sigma [mm] x y z: {sig[0]:.2f} {sig[1]:.2f} {sig[2]:.2f}   "
                         f"corr xy {corr[0, 1]:+.2f} xz {corr[0, 2]:+.2f} yz {corr[1, 2]:+.2f}")
    rej = ", ".join(f"{k} {v}" for k, v in sorted(report.rejections.items())) or "none"
    lines.append(f"rejections: {rej}")
    if report.unmapped_ids:
        lines.append("unmapped ids (ignored): " + " ".join(str(i) for i in report.unmapped_ids))
    return "\n".join(lines)


def _annotate(image: np.ndarray, report, out: str) -> None:
    import cv2

    img = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    for r in report.results:
        colour = (0, 200, 0) if r.status == "ok" else (0, 0, 255)
        q = np.round(r.corners * 16).astype(np.int32).reshape(-1, 1, 2)   # 4 fractional bits
        cv2.polylines(img, [q], True, colour, 1, cv2.LINE_AA, shift=4)
        tl = r.corners[0]
        cv2.circle(img, (int(round(tl[0])), int(round(tl[1]))), 3, (255, 0, 0), -1)
        label = f"{r.marker_id}" + ("" if r.status == "ok" else f" {r.status}")
        if r.r_C_iC is not None and r.status == "ok":
            label += f" {np.linalg.norm(r.r_C_iC):.2f}m"
        c = r.corners.mean(0)
        cv2.putText(img, label, (int(c[0]) - 10, int(c[1])), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    colour, 1, cv2.LINE_AA)
    if not cv2.imwrite(out, img):
        raise FiducialInsError(f"cannot write {out} (use a .png path in an existing folder)")


def cmd_detect(args: argparse.Namespace) -> int:
    from .markers import MarkerMap
    from .measurement import MarkerMeasurer

    camera = load_camera_info(args.camera_info)
    marker_map = MarkerMap.load(args.markers)
    image = _read_image(args.image)
    if image.shape != (camera.height, camera.width):
        raise FiducialInsError(f"image {args.image} is {image.shape[1]}x{image.shape[0]} but the "
                               f"camera info says {camera.width}x{camera.height}")
    _, report = MarkerMeasurer(marker_map, camera).process(0.0, image)
    if report.error:
        raise FiducialInsError(f"image rejected: {report.error}")
    print(format_report(report, camera))
    if args.annotate:
        _annotate(image, report, args.annotate)
        print(f"wrote {args.annotate}")
    return 0


# ---- make-map -----------------------------------------------------------------------------------
def add_make_map(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("make-map", help="write a grid marker map YAML",
                       description="Write an NX by NY grid of floor markers (facing up, ids "
                                   "row by row from --first-id), centred on the origin unless "
                                   "--origin is given, in the config/markers.yaml format.")
    p.add_argument("--nx", type=int, default=11, help="markers along x (default 11)")
    p.add_argument("--ny", type=int, default=11, help="markers along y (default 11)")
    p.add_argument("--spacing", type=float, default=1.0, help="centre distance [m] (default 1)")
    p.add_argument("--size", type=float, default=0.2, help="black-square edge [m] (default 0.2)")
    p.add_argument("--dictionary", default="DICT_APRILTAG_36h11",
                   help="cv2.aruco dictionary name (default DICT_APRILTAG_36h11)")
    p.add_argument("--first-id", type=int, default=0, help="id of the first marker (default 0)")
    p.add_argument("--origin", type=float, nargs=2, metavar=("X", "Y"),
                   help="position of the first marker [m] (default: grid centred on 0, 0)")
    p.add_argument("--out", required=True, help="output YAML file")
    p.set_defaults(func=cmd_make_map)


def cmd_make_map(args: argparse.Namespace) -> int:
    from .detector import aruco_dictionary
    from .markers import MAP_FILE_NOTE, MarkerMap

    dictionary = aruco_dictionary(args.dictionary)
    n_codes = int(dictionary.bytesList.shape[0])
    if not (math.isfinite(args.spacing) and math.isfinite(args.size)):
        raise ConfigError("--spacing and --size must be finite")
    if args.first_id < 0 or args.first_id + args.nx * args.ny > n_codes:
        raise ConfigError(f"{args.dictionary} has ids 0..{n_codes - 1}: a {args.nx}x{args.ny} grid "
                          f"from id {args.first_id} does not fit")
    mm = MarkerMap.grid(args.nx, args.ny, args.spacing, args.size,
                        origin=None if args.origin is None else tuple(args.origin),
                        dictionary=args.dictionary, first_id=args.first_id)
    header = (f"# {args.nx} x {args.ny} {args.dictionary} markers of {args.size} m, "
              f"{args.spacing} m apart.\n# Written by: fiducial_ins make-map --nx {args.nx} "
              f"--ny {args.ny} --spacing {args.spacing} --size {args.size} --dictionary "
              f"{args.dictionary} --first-id {args.first_id}"
              + ("" if args.origin is None else f" --origin {args.origin[0]} {args.origin[1]}")
              + "\n" + MAP_FILE_NOTE)
    try:
        mm.save(args.out, header=header)
    except OSError as e:
        raise FiducialInsError(f"cannot write {args.out}: {e.strerror}") from None
    print(f"wrote {len(mm)} markers to {args.out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """These two subcommands on their own (``python -m fiducial_ins_ros.vision.cli_detect``),
    with the error handling of ``fiducial_ins``."""
    import sys

    parser = argparse.ArgumentParser(prog="fiducial_ins", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_detect(sub)
    add_make_map(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FiducialInsError as e:
        print(f"fiducial_ins {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
