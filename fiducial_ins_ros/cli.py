"""The ``fiducial_ins`` command: offline tools, no DDS (``demo`` starts the two nodes).

Subcommands:
  simulate  write a simulated rosbag2 mcap (the topics sim_node publishes, ground truth included)
  run       the estimator over a bag as fast as it goes; writes odometry, diagnostics, biases and
            per-image update results, and prints what happened
  demo      sim_node + estimator_node over DDS on localhost, then RMSE, rates and a PNG
  detect    ids, corners, r_C and covariance of the markers in one image (vision/cli_detect.py)
  make-map  write a grid marker map YAML (vision/cli_detect.py)
  tune      noise densities, corner noise and camera time offset from a bag (eval/tune.py)

Each subcommand is one ``add_*`` function (its arguments) and one ``cmd_*`` function (its work);
errors of this package are printed as one line, without a traceback, with exit status 1 (2 for
bad arguments).
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

from .errors import FiducialInsError

__all__ = ["main", "build_parser"]


# ---- simulate -----------------------------------------------------------------------------------
def add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="write a simulated rosbag2 mcap",
                       description="Simulate IMU, rendered camera images, camera_info and ground "
                                   "truth and write them to a rosbag2 mcap.")
    p.add_argument("--scenario", default="figure8", help="hover, figure8 or aggressive")
    p.add_argument("--duration", type=float, default=60.0, help="seconds (default 60)")
    p.add_argument("--out", required=True, help="output: NAME.mcap (one file) or a directory")
    p.add_argument("--imu-rate", type=float, default=200.0, help="Hz (default 200)")
    p.add_argument("--camera-rate", type=float, default=30.0, help="Hz (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--start-time", type=float, default=100.0, help="stamp of the first sample [s]")
    p.add_argument("--compressed", action="store_true", help="also write png CompressedImage")
    p.add_argument("--no-raw", action="store_true", help="do not write raw Image messages")
    p.add_argument("--params", help="estimator params file (its mountings are simulated)")
    p.add_argument("--profile", choices=("ideal", "realistic"), default="ideal",
                   help="sensor errors (sim/profiles.py): ideal (datasheet IMU, clean renders; "
                        "default) or realistic (a real vehicle's IMU errors, lens distortion, map "
                        "errors, dropped frames)")
    p.add_argument("--camera-delay", type=float, default=0.0, metavar="S",
                   help="stamp the images this many seconds late (a camera-IMU time offset for "
                        "camera.time_offset to undo; default 0)")
    p.add_argument("--still", type=float, default=0.0, metavar="S",
                   help="stand still for S seconds before the motion (a still segment, as before "
                        "take-off, for `fiducial_ins tune`'s Allan deviation; default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from .offline import load_params_file, simulate_bag
    from .pipeline import PipelineConfig, package_config_file
    from .ros.sim_source import SimSettings
    from .sim.trajectory import make_trajectory
    from .vision.markers import MarkerMap

    try:
        make_trajectory(args.scenario, args.still)
    except ValueError as e:
        raise FiducialInsError(str(e)) from None
    values = load_params_file(args.params)
    marker_map = MarkerMap.load(values["marker_map"] or package_config_file("markers.yaml"))
    settings = SimSettings(scenario=args.scenario, duration_s=args.duration,
                           imu_rate_hz=args.imu_rate, camera_rate_hz=args.camera_rate,
                           seed=args.seed, start_ns=int(round(args.start_time * 1e9)),
                           marker_map=marker_map, estimator=PipelineConfig.from_params(values).estimator,
                           compressed=args.compressed, raw_images=not args.no_raw,
                           profile=args.profile, camera_delay_s=args.camera_delay, still_s=args.still,
                           world_frame=values["frames.world"], body_frame=values["frames.body"])
    n = simulate_bag(args.out, settings, progress=not args.quiet)
    print(f"wrote {n} messages to {args.out}")
    return 0


# ---- run ----------------------------------------------------------------------------------------
def add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the estimator over a bag",
                       description="Run the estimator over a rosbag2 (mcap file or directory) as "
                                   "fast as it goes and write /fiducial_ins/odom, /diagnostics, "
                                   "/fiducial_ins/imu_bias and /fiducial_ins/frame_updates (and "
                                   "the ground truth when present) to OUT; print a summary.")
    p.add_argument("bag", help="input rosbag2: NAME.mcap or a directory")
    p.add_argument("--out", required=True, help="output: NAME.mcap or a directory")
    p.add_argument("--force", action="store_true", help="replace OUT if it is a bag already")
    p.add_argument("-r", "--remap", action="append", default=[], metavar="FROM:=TO",
                   help="read input topic FROM from the bag's topic TO, as ROS spells it "
                        "(several allowed), e.g. -r /imu/data:=/mavros/imu/data; FROM is one of "
                        "/imu/data, /camera/image_raw, /camera/image_raw/compressed, "
                        "/camera/camera_info, /ground_truth/odom, /ground_truth/imu_bias")
    p.add_argument("--params", help="ROS params file (config/estimator.yaml layout)")
    p.add_argument("--workers", type=int, default=2, help="detection threads (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    from .offline import load_params_file, parse_remaps, run_bag

    remap = parse_remaps(args.remap)
    values = load_params_file(args.params)
    s = run_bag(args.bag, args.out, values, progress=not args.quiet, workers=args.workers,
                remap=remap, force=args.force)
    print(s.text())
    print(f"wrote {args.out}")
    if s.error:
        print(f"fiducial_ins run: error: {s.error}; the output holds everything before it",
              file=sys.stderr)
        return 1
    return 0


# ---- demo ---------------------------------------------------------------------------------------
def add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="sim_node + estimator_node over DDS, then RMSE and a plot",
                       description="Start sim_node and estimator_node as two processes over DDS "
                                   "on localhost, record the estimate and the ground truth, then "
                                   "print RMSE, rates and markers used and write a PNG.")
    p.add_argument("--scenario", default="figure8")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=1.0, help="sim speed (x real time)")
    p.add_argument("--png", default="demo.png", help="output plot (default demo.png)")
    p.add_argument("--params", help="estimator params file")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(args.scenario, args.duration, args.rate, args.png, args.params)


# ---- eval / study (fiducial_ins_ros.eval) ---------------------------------------------------------
def add_eval(sub: argparse._SubParsersAction) -> None:
    from .eval.commands import add_eval_arguments

    p = sub.add_parser("eval", help="ATE, RPE, NEES of a run against ground truth; PNG and TUM",
                       description="Evaluate /fiducial_ins/odom against /ground_truth/odom (same "
                                   "bag or --gt): print the metrics, write a PNG report and TUM files.")
    add_eval_arguments(p)
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from .eval.commands import run_eval

    return run_eval(args)


def add_study(sub: argparse._SubParsersAction) -> None:
    from .eval.commands import add_study_arguments

    p = sub.add_parser("study", help="Monte-Carlo study: EKF vs tag-only, IMU-only, RTS smoother",
                       description="N seeded signal-level runs per case (trajectory x camera rate "
                                   "x map); one table of mean and spread per estimator.")
    add_study_arguments(p)
    p.set_defaults(func=cmd_study)


def cmd_study(args: argparse.Namespace) -> int:
    from .eval.commands import run_study_command

    return run_study_command(args)


def add_tune(sub: argparse._SubParsersAction) -> None:
    from .eval.commands import add_tune_arguments

    p = sub.add_parser("tune", help="noise densities, corner noise and time offset from a bag",
                       description="Tune the estimator's noise on a recording: Allan deviation "
                                   "of the IMU where the bag stands still, then maximum "
                                   "likelihood of the innovations over repeated offline runs; "
                                   "prints NIS (and NEES with ground truth) before and after and "
                                   "writes a commented params file.")
    add_tune_arguments(p)
    p.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> int:
    from .eval.commands import run_tune_command

    return run_tune_command(args)


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [add_simulate, add_run, add_demo,
                                                              add_eval, add_study, add_tune]

# vision subcommands (detect, make-map) live with the vision code
from .vision.cli_detect import add_detect, add_make_map  # noqa: E402

SUBCOMMANDS += [add_detect, add_make_map]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fiducial_ins", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fiducial_ins``; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FiducialInsError as e:
        print(f"fiducial_ins {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"fiducial_ins {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
