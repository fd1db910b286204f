"""Which realistic-profile effect biases ``fiducial_ins tune``'s t_d (issue 12, part 5).

The bag: bench_tune's realistic figure-eight (20 s, 3 s still, images stamped 20 ms late, seed
4), detected and measured once (:func:`..eval.tune.measure_bag`). The parameters other than t_d
are held at what ``tune`` finds on that bag (densities, corner scale, map sigma; passed on the
command line or searched once). For each variant the innovations' -2 log L
(:func:`..eval.tune.evaluate`, t_d held as in the search) is evaluated on a t_d grid and its
argmax reported (the grid's best point refined by a parabola through it and its neighbours).

Variants without re-rendering (the measured marker frames are kept):

* IMU effects off one at a time (or all off, or one on over all off): the IMU record is drawn
  again with :func:`imu_variant`, which consumes the simulator's random stream exactly as
  :func:`..sim.imu.simulate_imu` does and zeroes the effects asked (white noise and bias random
  walk: back to the datasheet densities), so every other draw stays the bag's;
* map error off: each observation's mapped position replaced by where the marker really is
  (:func:`..sim.profiles.perturbed_map`), i.e. the filter is given the true map.

The camera's effects (lens, blur, exposure, light, drops) need a re-rendered bag:
``--camera-ideal`` renders one with the ideal camera and the realistic IMU and map.

``white_seed:N``: the bag's white IMU noise drawn again from another seed (same densities), to
tell a bias from the spread of one bag's argmax.

``nice -n 5 .venv/bin/python bench/bench_td_attribution.py --cache /tmp/fig8.pkl`` (measuring
the bag: 45 s; each variant 21 filter runs, 5-15 s on 2 cores); ``--gate 0.999999`` opens the
gate. What it showed (BENCHMARKS.md, "Tuning on a bag"): with the params' gate the objective along
t_d is piecewise smooth with a step of about 80 at -31 ms where 7 markers change sides of the
gate, which is the search's 11 ms error; the effects' "attribution" there only says which
realisations put a step near some t_d. With the gate open the argmax is -25.5 ms, moved by the
white noise's level alone (datasheet densities: -21.4), and over 9 white-noise draws -23.1 ms on
average, spread 2.8 ms.
"""
from __future__ import annotations

import argparse
import pickle
import tempfile
import time
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from fiducial_ins_ros.core.measurements import ImuSample, MarkerFrame
from fiducial_ins_ros.eval import tune as T
from fiducial_ins_ros.offline import load_params_file, simulate_bag
from fiducial_ins_ros.ros.sim_source import SimSettings
from fiducial_ins_ros.sim import imu as simimu
from fiducial_ins_ros.sim.imu import ImuNoiseModel
from fiducial_ins_ros.sim.profiles import PROFILES, REALISTIC, get_profile, perturbed_map
from fiducial_ins_ros.sim.render import CameraRealism
from fiducial_ins_ros.sim.trajectory import make_trajectory
from fiducial_ins_ros.vision.markers import MarkerMap

DELAY = 0.02
SEED = 4
SETTINGS = SimSettings(scenario="figure8", duration_s=20.0, still_s=3.0, camera_delay_s=DELAY,
                       seed=SEED, profile="realistic")
#: the IMU effects :func:`imu_variant` can switch off
IMU_EFFECTS = ("white", "bias_rw", "turn_on", "scale_g", "misalign_g", "scale_a", "misalign_a",
               "vib_g", "vib_a")
GRID = np.arange(-0.040, 0.0001, 0.002)


def imu_variant(settings: SimSettings, off: frozenset = frozenset()) -> simimu.ImuStream:
    """The bag's IMU record with the effects in ``off`` zeroed (module docstring); ``off``
    empty gives the bag's own readings."""
    traj = make_trajectory(settings.scenario, settings.still_s)
    from fiducial_ins_ros.core.config import EstimatorConfig

    D_BI = EstimatorConfig.default().D_BI
    noise = get_profile(settings.profile).draw(settings.seed).imu_noise
    base = ImuNoiseModel()
    rng = np.random.default_rng(settings.seed)
    dt = 1.0 / settings.imu_rate_hz
    n = int(round(settings.duration_s * settings.imu_rate_hz)) + 1
    t = np.arange(n) * dt
    truth = traj.sample_many(t)
    f_B = np.array([s.specific_force_B for s in truth])
    w_B = np.array([s.omega_B for s in truth])
    nav = np.array([np.concatenate((s.r_G, s.v_G, s.alpha)) for s in truth])
    ba0 = simimu._turn_on_bias(rng, noise.initial_accel_bias_sigma, noise.initial_accel_bias_max)
    bg0 = simimu._turn_on_bias(rng, noise.initial_gyro_bias_sigma, noise.initial_gyro_bias_max)
    if "turn_on" in off:
        ba0, bg0 = 0.0 * ba0, 0.0 * bg0
    steps_a = rng.normal(0.0, noise.accel_bias_random_walk * np.sqrt(dt), (n, 3))
    steps_g = rng.normal(0.0, noise.gyro_bias_random_walk * np.sqrt(dt), (n, 3))
    if "bias_rw" in off:
        steps_a *= base.accel_bias_random_walk / noise.accel_bias_random_walk
        steps_g *= base.gyro_bias_random_walk / noise.gyro_bias_random_walk
    steps_a[0] = steps_g[0] = 0.0
    ba = ba0 + np.cumsum(steps_a, axis=0)
    bg = bg0 + np.cumsum(steps_g, axis=0)
    wa = rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    wg = rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    for e in off:
        if e.startswith("white_seed:"):        # the white noise drawn again, other seed
            r2 = np.random.default_rng([int(e.split(":")[1]), 0x717])
            wa = r2.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
            wg = r2.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    if "white" in off:
        wa *= base.accel_noise_density / noise.accel_noise_density
        wg *= base.gyro_noise_density / noise.gyro_noise_density
    E_a, E_g = simimu._axis_errors(rng, noise), simimu._axis_errors(rng, noise)
    diag = np.eye(3, dtype=bool)
    for E, s in ((E_a, "a"), (E_g, "g")):
        if f"scale_{s}" in off:
            E[diag] = 0.0
        if f"misalign_{s}" in off:
            E[~diag] = 0.0
    f_I, w_I = f_B @ D_BI, w_B @ D_BI
    f_I = f_I + f_I @ E_a.T
    w_I = w_I + w_I @ E_g.T
    vib_a = simimu._vibration(rng, t, noise.vibration_accel_rms, noise.vibration_band_hz)
    vib_g = simimu._vibration(rng, t, noise.vibration_gyro_rms, noise.vibration_band_hz)
    if "vib_a" in off:
        vib_a = 0.0 * vib_a
    if "vib_g" in off:
        vib_g = 0.0 * vib_g
    accel_I = f_I + (ba + wa) @ D_BI + vib_a
    gyro_I = w_I + (bg + wg) @ D_BI + vib_g
    return simimu.ImuStream(t, accel_I, gyro_I, ba, bg, nav, D_BI)


def with_imu(data: T.TuneData, stream: simimu.ImuStream) -> T.TuneData:
    """``data`` with its IMU samples' readings replaced by ``stream``'s (same order)."""
    events, k = [], 0
    for e in data.events:
        if isinstance(e, ImuSample):
            events.append(ImuSample(e.t, stream.accel[k].copy(), stream.gyro[k].copy()))
            k += 1
        else:
            events.append(e)
    if k != len(stream):
        raise RuntimeError(f"{k} IMU samples in the bag, {len(stream)} drawn")
    return replace(data, events=events)


def with_true_map(data: T.TuneData, settings: SimSettings) -> T.TuneData:
    """``data`` with every observation's mapped position where the marker really is."""
    true = perturbed_map(MarkerMap.grid(), get_profile(settings.profile)
                         .draw(settings.seed).map_error_sigma, settings.seed)
    events = []
    for e in data.events:
        if isinstance(e, MarkerFrame):
            e = replace(e, observations=tuple(
                replace(o, r_G_iG=np.array(true.markers[o.marker_id].r_G_iG, float))
                for o in e.observations))
        events.append(e)
    return replace(data, events=events)


_DATA = None


def _init(data):
    global _DATA
    _DATA = data


def _job(cand):
    e = T.evaluate(_DATA, cand)
    return e.objective, e.gated


def profile_td(data: T.TuneData, fixed: dict, grid=GRID, workers: int = 2):
    """-2 log L over ``grid`` [s] with ``fixed`` held: (objectives, markers gated, argmax
    [s])."""
    cands = [{**fixed, "camera.time_offset": float(td)} for td in grid]
    with get_context("fork").Pool(workers, initializer=_init, initargs=(data,)) as pool:
        out = np.array(pool.map(_job, cands))
    return out[:, 0], out[:, 1].astype(int), refine(grid, out[:, 0])


def refine(grid, f) -> float:
    """The grid's best point moved to the vertex of the parabola through it and its
    neighbours."""
    i = int(np.nanargmin(f))
    if 0 < i < len(grid) - 1:
        fm, f0, fp = f[i - 1], f[i], f[i + 1]
        c = fm - 2 * f0 + fp
        if c > 0:
            return float(grid[i] + 0.5 * (grid[1] - grid[0]) * (fm - fp) / c)
    return float(grid[i])


def measured(settings: SimSettings, values: dict, cache: Path | None) -> T.TuneData:
    if cache is not None and cache.exists():
        return pickle.loads(cache.read_bytes())
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "bag.mcap"
        simulate_bag(bag, settings, progress=False)
        data = T.measure_bag(bag, values)
    if cache is not None:
        cache.write_bytes(pickle.dumps(data))
    return data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", type=Path, default=None, help="pickle of the measured bag")
    ap.add_argument("--fixed", default=None,
                    help="accel,gyro,corner_scale,map_sigma (default: tune the bag once)")
    ap.add_argument("--variants", default="all",
                    help="comma list: full, imu_off, map_off, off:EFFECT, only:EFFECT")
    ap.add_argument("--gate", type=float, default=None,
                    help="gate.probability of the runs (default: the params'; 0.999999 keeps "
                         "the gate's decisions from changing along t_d)")
    ap.add_argument("--camera-ideal", action="store_true",
                    help="also a bag rendered with the ideal camera (slow)")
    a = ap.parse_args()
    values = load_params_file(None)
    t0 = time.perf_counter()
    data = measured(SETTINGS, values, a.cache)
    if a.gate is not None:
        values = {**values, "gate.probability": a.gate}
        data = replace(data, values=values)
    print(f"measured: {data.images} images, {data.markers} markers "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if a.fixed:
        acc, gyr, k, ms = (float(v) for v in a.fixed.split(","))
    else:
        r = T.tune(None, values, workers=2, data=data, log=lambda s: None)
        acc, gyr = r.after["imu.accel_noise_density"], r.after["imu.gyro_noise_density"]
        k = r.after["vision.sigma_px"] / float(values["vision.sigma_px"])
        ms = r.after["map.position_sigma"]
        print(f"tuned: t_d {1e3 * r.after['camera.time_offset']:.2f} ms, --fixed "
              f"{acc:.6g},{gyr:.6g},{k:.6g},{ms:.6g}", flush=True)
    fixed = {"imu.accel_noise_density": acc, "imu.gyro_noise_density": gyr,
             "corner_scale": k, "map.position_sigma": ms}
    own = imu_variant(SETTINGS)
    bag_acc = np.array([e.accel for e in data.imu])
    redraw = float(np.abs(bag_acc - own.accel).max())
    print(f"check: redrawn IMU = bag's to {redraw:.2g} m/s^2", flush=True)
    if not redraw <= 1e-9:     # the simulator's random stream changed: every variant would be off
        raise SystemExit(f"the redrawn IMU record is not the bag's ({redraw:.3g} m/s^2 off)")
    variants = {"full": lambda: data,
                "map_off": lambda: with_true_map(data, SETTINGS),
                "imu_off": lambda: with_imu(data, imu_variant(SETTINGS, frozenset(IMU_EFFECTS))),
                "imu_off+map_off": lambda: with_true_map(
                    with_imu(data, imu_variant(SETTINGS, frozenset(IMU_EFFECTS))), SETTINGS)}
    for e in IMU_EFFECTS:
        variants[f"off:{e}"] = (lambda e=e: with_imu(data, imu_variant(SETTINGS, frozenset({e}))))
        variants[f"only:{e}"] = (lambda e=e: with_imu(
            data, imu_variant(SETTINGS, frozenset(IMU_EFFECTS) - {e})))
    for j in range(1, 9):
        variants[f"white_seed:{j}"] = (lambda j=j: with_imu(
            data, imu_variant(SETTINGS, frozenset({f"white_seed:{j}"}))))
    names = list(variants) if a.variants == "all" else a.variants.split(",")
    print(f"gate.probability {values['gate.probability']}")
    print("| variant | t_d argmax [ms] (truth -20) | -2 log L at argmax - at truth "
          "| gated at argmax / at truth |")
    print("|---|---:|---:|---:|")
    for name in names:
        t1 = time.perf_counter()
        f, g, td = profile_td(variants[name](), fixed)
        print(_line(name, f, g, td) + f" ({time.perf_counter() - t1:.0f} s)", flush=True)
    if a.camera_ideal:
        PROFILES["realistic_camera_ideal"] = replace(REALISTIC, name="realistic_camera_ideal",
                                                     camera=CameraRealism.ideal())
        s = replace(SETTINGS, profile="realistic_camera_ideal")
        d2 = measured(s, values, None)
        if a.gate is not None:
            d2 = replace(d2, values=values)
        print(_line("camera ideal (IMU, map realistic)", *profile_td(d2, fixed)), flush=True)
        print(_line("camera ideal, map off", *profile_td(with_true_map(d2, s), fixed)),
              flush=True)


def _line(name: str, f, g, td: float) -> str:
    i, i20 = int(np.nanargmin(f)), int(np.argmin(np.abs(GRID + DELAY)))
    return f"| {name} | {1e3 * td:.2f} | {f[i] - f[i20]:.1f} | {g[i]} / {g[i20]} |"


if __name__ == "__main__":
    main()
