#!/usr/bin/env python3
"""What simple temporal filters of a tracked recording's kinematics would do to its error.

An analysis behind the README's lateral-shift paragraph, not part of the tracker: reads
`/kinematics` and `/ground_truth/kinematics` of FILE.mcap with the official reader
(`pip install mcap mcap-protobuf-support numpy`) and prints, for each of the six quantities,
the raw RMSE, the lag-1 autocorrelation of the error, and the RMSE after causal means of the
last k frames, α–β filters, centred (offline) means and the tracker's constant-velocity
Kalman filter (`src/kinematics/filter.rs`, re-implemented here) over a sweep of its
settings; when the session wrote it, the RMSE of its own `/kinematics/filtered`; and the
filter's responses at the lateral shift's default settings (step, fast shift, white noise),
which need no recording.

    python3 docs/kinematics_filters.py chair_rise_ml_motion.mcap
    python3 docs/kinematics_filters.py        # the responses only
"""
import math
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

MEASURED, TRUTH, FILTERED = "/kinematics", "/ground_truth/kinematics", "/kinematics/filtered"


def read(path):
    by_topic = {MEASURED: {}, TRUTH: {}, FILTERED: {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=list(by_topic)):
            by_topic[channel.topic].setdefault(message.log_time, decoded)
    return by_topic


def rmse(estimate, truth):
    return math.sqrt(np.nanmean((estimate - truth) ** 2))


# The tracker's defaults for the lateral shift (src/kinematics/filter.rs).
DEFAULT_SD, DEFAULT_ACCELERATION = 0.5, 10.0


def kalman(m, times_ns, sd, acceleration_sd):
    """The constant-velocity Kalman filter of src/kinematics/filter.rs (no resets: the caller's
    series is one session); a NaN measurement is skipped, its interval bridged."""
    x, p, last, out = None, None, None, []
    for z, t in zip(m, times_ns):
        if np.isnan(z):
            out.append(np.nan)
            continue
        if x is None:
            x, p, last = np.array([z, 0.0]), np.diag([sd * sd, 1e4 * sd * sd]), t
            out.append(z)
            continue
        dt = (t - last) * 1e-9
        last = t
        f = np.array([[1.0, dt], [0.0, 1.0]])
        g = np.array([0.5 * dt * dt, dt])
        x = f @ x
        p = f @ p @ f.T + acceleration_sd ** 2 * np.outer(g, g)
        k = p[:, 0] / (p[0, 0] + sd * sd)
        x = x + k * (z - x[0])
        p = p - np.outer(k, p[0, :])
        out.append(x[0])
    return np.array(out)


def responses():
    """The default lateral-shift filter on made-up inputs at 7.5 fps."""
    frame_ns = 1e9 / 7.5
    t = np.arange(200) * frame_ns
    step = np.where(np.arange(200) >= 10, 2.0, 0.0)
    f = kalman(step, t, DEFAULT_SD, DEFAULT_ACCELERATION)
    settled = next(k for k in range(10, 200) if np.all(np.abs(f[k:] - 2.0) < 0.2)) - 10
    print(f"default lateral-shift filter ({DEFAULT_SD} mm, {DEFAULT_ACCELERATION} mm/s²): "
          f"a 2 mm step within 10 % after {settled} frames, overshoot {f.max() - 2.0:.2f} mm")
    s = np.clip((t * 1e-9 - 1.0) / 0.5, 0.0, 1.0)
    shift = 3.0 * (0.5 - 0.5 * np.cos(math.pi * s))
    f = kalman(shift, t, DEFAULT_SD, DEFAULT_ACCELERATION)
    print(f"  a 3 mm shift within 0.5 s (raised cosine): largest error {np.abs(f - shift).max():.2f} mm")
    noise = np.random.default_rng(1).normal(0.0, DEFAULT_SD, 5000)
    f = kalman(noise, np.arange(5000) * frame_ns, DEFAULT_SD, DEFAULT_ACCELERATION)
    print(f"  white noise: SD {f[100:].std() / DEFAULT_SD:.2f} of itself")


def main():
    responses()
    if len(sys.argv) == 1:
        return
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    by_topic = read(sys.argv[1])
    times = sorted(by_topic[TRUTH])
    if not times:
        sys.exit(f"{sys.argv[1]}: no {TRUTH} messages")
    times_ns = np.array(times, dtype=float)

    def series(topic, name):
        return np.array(
            [getattr(by_topic[topic][t], name) if t in by_topic[topic] else np.nan for t in times]
        )

    for name in ["flexion_deg", "varus_deg", "internal_rotation_deg", "lateral_shift_mm",
                 "anterior_drawer_mm", "distraction_mm"]:
        m, g = series(MEASURED, name), series(TRUTH, name)
        e = m - g
        ok = ~np.isnan(e)
        print(f"{name}: truth {np.nanmin(g):.2f} to {np.nanmax(g):.2f}, "
              f"frame steps SD {np.nanstd(np.diff(g)):.3f}, raw RMSE {rmse(m, g):.3f}, "
              f"error lag-1 autocorrelation {np.corrcoef(e[ok][:-1], e[ok][1:])[0, 1]:.2f}")
        for k in [2, 3, 5]:
            f = np.array([np.nanmean(m[max(0, i - k + 1):i + 1]) for i in range(len(m))])
            print(f"  causal mean of {k}: {rmse(f, g):.3f}")
        for a in [0.3, 0.5, 0.7]:
            b = a * a / (2 - a)
            x, v, out = m[ok][0], 0.0, []
            for z in m:
                if np.isnan(z):
                    out.append(np.nan)
                    continue
                xp = x + v
                r = z - xp
                x, v = xp + a * r, v + b * r
                out.append(x)
            print(f"  alpha-beta, alpha {a}: {rmse(np.array(out), g):.3f}")
        for k in [1, 2, 3]:
            f = np.array([np.nanmean(m[max(0, i - k):i + k + 1]) for i in range(len(m))])
            print(f"  centred mean of {2 * k + 1} (offline): {rmse(f, g):.3f}")
        raw = rmse(m, g)
        # Measurement SD as a multiple of the quantity's own RMSE (deg or mm); acceleration
        # SD in deg/s² or mm/s². The lateral shift also at the tracker's 0.5 mm.
        sds = [0.5 * raw, raw, 2.0 * raw] + ([DEFAULT_SD] if name == "lateral_shift_mm" else [])
        for sd in sds:
            row = " ".join(
                f"{a:g}: {rmse(kalman(m, times_ns, sd, a), g):.3f}"
                for a in [2, 3, 5, 8, 10, 15, 20, 30, 50]
            )
            print(f"  Kalman, measurement SD {sd:.3f}, acceleration SD {row}")
        if by_topic[FILTERED]:
            print(f"  recorded {FILTERED}: {rmse(series(FILTERED, name), g):.3f}")


if __name__ == "__main__":
    main()
