"""The work behind ``fiducial_ins eval``, ``study`` and ``tune`` (cli.py registers them).

Errors are :class:`~fiducial_ins_ros.errors.FiducialInsError` subclasses, printed by the CLI as
one line.
"""
from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_eval_arguments", "run_eval", "add_study_arguments", "run_study_command",
           "add_scheduler_argument", "add_tune_arguments", "run_tune_command"]


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="bag with /fiducial_ins/odom (as `fiducial_ins run` writes it)")
    p.add_argument("--gt", help="the truth: a bag (default: the same bag) or a TUM file "
                                "(FILE.tum / .txt: t x y z qx qy qz qw)")
    p.add_argument("--gt-topic", help="truth topic in the bag (default /ground_truth/odom): "
                                      "nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                                      "PoseWithCovarianceStamped, TransformStamped or /tf")
    p.add_argument("--gt-child-frame", help="with /tf (tf2_msgs/TFMessage) or TransformStamped: "
                                            "the child frame whose pose is the truth")
    p.add_argument("--gt-body-offset", type=float, nargs=7, metavar=("X", "Y", "Z", "QX", "QY",
                                                                     "QZ", "QW"),
                   help="the fixed transform from the tracked rigid body to base_link (its "
                        "position [m] and orientation in the rigid body's frame), for motion "
                        "capture")
    fig = p.add_mutually_exclusive_group()
    fig.add_argument("--png", help="report figure (default: BAG_STEM_eval.png beside the bag)")
    fig.add_argument("--no-png", action="store_true",
                     help="no report figure (the metrics and the TUM files only)")
    p.add_argument("--tum", help="estimate as a TUM file (default: BAG_STEM.tum); the truth, "
                                 "interpolated onto the same stamps, goes to ..._gt.tum")
    p.add_argument("--max-gap", type=float, default=0.05,
                   help="largest truth gap [s] to interpolate across (default 0.05)")


def _default(bag: Path, suffix: str) -> Path:
    stem = bag.stem if bag.suffix == ".mcap" else bag.name
    return bag.parent / f"{stem}{suffix}"


def run_eval(args: argparse.Namespace) -> int:
    from .report import evaluate_bag, metrics_table, write_outputs

    bag = Path(args.bag)
    ev = evaluate_bag(bag, args.gt, args.max_gap, args.gt_topic, args.gt_child_frame,
                      tuple(args.gt_body_offset) if args.gt_body_offset else None)
    png = None if args.no_png else Path(args.png) if args.png else _default(bag, "_eval.png")
    tum = Path(args.tum) if args.tum else _default(bag, ".tum")
    tum_gt = tum.with_name(tum.stem + "_gt" + tum.suffix)
    print(metrics_table(ev))
    if ev.bias_estimate is None:
        print("bias panels skipped: the bag has no /fiducial_ins/imu_bias (nav_msgs/Odometry "
              "carries no biases)")
    elif ev.bias_truth is None:
        print("bias panels without truth: the truth bag has no /ground_truth/imu_bias")
    if ev.frame_updates is None:
        print("NIS panel skipped: the bag has no /fiducial_ins/frame_updates")
    for p in write_outputs(ev, png, tum, tum_gt):
        print(f"wrote {p}")
    return 0


def add_scheduler_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the jobs on this Dask cluster (dask.distributed, e.g. "
                        "tcp://10.0.0.5:8786) instead of local processes")


def add_study_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=20, help="seeded runs per case (default 20)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds per run (default 30)")
    p.add_argument("--settle", type=float, default=1.0,
                   help="seconds after the start not scored, for every estimator (default 1)")
    p.add_argument("--cases", nargs="*", default=None,
                   help="subset as TRAJECTORY:RATE:MAP, e.g. figure8:30:dense (default: all 12)")
    p.add_argument("--no-smoother", action="store_true", help="skip the RTS smoother")
    p.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    add_scheduler_argument(p)
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--profile", choices=("ideal", "realistic"), default="realistic",
                   help="sensor profile (sim/profiles.py; default realistic: a real vehicle's IMU, "
                        "camera and map errors, the filter starting itself from the markers)")


def parse_case(text: str):
    from ..errors import ConfigError
    from .study import MAPS, StudyCase

    try:
        tr, rate, m = text.split(":")
        case = StudyCase(tr, float(rate), m)
    except ValueError:
        raise ConfigError(f"case {text!r} must be TRAJECTORY:RATE:MAP, e.g. figure8:30:dense") from None
    if m not in MAPS:
        raise ConfigError(f"map {m!r} in case {text!r} must be one of {sorted(MAPS)}")
    from ..sim.trajectory import TRAJECTORIES

    if tr not in TRAJECTORIES:
        raise ConfigError(f"trajectory {tr!r} in case {text!r} must be one of {sorted(TRAJECTORIES)}")
    return case


def run_study_command(args: argparse.Namespace) -> int:
    from .study import baselines_table, run_study, study_table

    cases = [parse_case(c) for c in args.cases] if args.cases else None
    summaries, wall = run_study(cases, args.runs, args.duration, args.settle,
                                not args.no_smoother, args.workers, args.seed, args.profile,
                                scheduler=args.scheduler)
    print(f"profile {args.profile}: {args.runs} runs of {args.duration:g} s per case, scored after {args.settle:g} s; "
          f"{wall:.0f} s wall time\n")
    print(study_table(summaries))
    print()
    print(baselines_table(summaries))
    return 0


def add_tune_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="input rosbag2 (mcap file or directory) with IMU, camera images "
                               "and camera_info, as `fiducial_ins run` reads it")
    p.add_argument("--out", help="params file to write (default: BAG_STEM_tuned.yaml beside the "
                                 "bag)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.add_argument("--params", help="your ROS params file: its keys are kept, the tuned ones "
                                    "replaced (default: the package's defaults)")
    p.add_argument("-r", "--remap", action="append", default=[], metavar="FROM:=TO",
                   help="input topic FROM read from the bag's topic TO, as for `fiducial_ins run`")
    p.add_argument("--workers", type=int, default=2,
                   help="local processes for the filter runs (default 2; 1: this process)")
    add_scheduler_argument(p)
    p.add_argument("--burn-in", type=float, default=2.0, metavar="S",
                   help="seconds after the first marker whose images are not scored (default 2)")
    p.add_argument("--rounds", type=int, default=12, help="most search rounds (default 12)")


def run_tune_command(args: argparse.Namespace) -> int:
    from ..core.config import load_yaml
    from ..errors import ConfigError
    from ..offline import load_params_file, parse_remaps
    from .tune import params_file_text, summary_text, tune

    bag = Path(args.bag)
    out = Path(args.out) if args.out else _default(bag, "_tuned.yaml")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists already; remove it, choose another --out or add --force")
    if not out.parent.is_dir():
        raise ConfigError(f"cannot write {out}: the folder {out.parent} does not exist")
    if args.workers < 1 or args.rounds < 1 or not args.burn_in >= 0:
        raise ConfigError("--workers and --rounds must be >= 1 and --burn-in >= 0")
    values = load_params_file(args.params)
    user = {} if args.params is None else load_yaml(args.params)
    user.pop("use_sim_time", None)
    result = tune(bag, values, parse_remaps(args.remap), workers=args.workers,
                  scheduler=args.scheduler, burn_in_s=args.burn_in, max_rounds=args.rounds)
    print()
    print(summary_text(result))
    out.write_text(params_file_text(result, user, str(bag)))
    print(f"wrote {out}")
    return 0
