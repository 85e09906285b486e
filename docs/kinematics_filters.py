#!/usr/bin/env python3
"""What simple temporal filters of a tracked recording's kinematics would do to its error.

An analysis behind the README's lateral-shift paragraph, not part of the tracker: reads
`/kinematics` and `/ground_truth/kinematics` of FILE.mcap with the official reader
(`pip install mcap mcap-protobuf-support numpy`) and prints, per DOF, the raw RMSE, the lag-1
autocorrelation of the error, and the RMSE after causal means of the last k frames, an α–β
filter, and centred (offline) means; and, when the session wrote it, the RMSE of its own
`/kinematics/filtered` (the tracker's constant-velocity Kalman filter, `src/kinematics/filter.rs`).

    python3 docs/kinematics_filters.py chair_rise_ml_motion.mcap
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


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    by_topic = read(sys.argv[1])
    times = sorted(by_topic[TRUTH])
    if not times:
        sys.exit(f"{sys.argv[1]}: no {TRUTH} messages")

    def series(topic, name):
        return np.array(
            [getattr(by_topic[topic][t], name) if t in by_topic[topic] else np.nan for t in times]
        )

    for name in ["lateral_shift_mm", "internal_rotation_deg", "flexion_deg"]:
        m, g = series(MEASURED, name), series(TRUTH, name)
        e = m - g
        print(f"{name}: truth {np.nanmin(g):.2f} to {np.nanmax(g):.2f}, "
              f"frame steps SD {np.nanstd(np.diff(g)):.3f}, raw RMSE {rmse(m, g):.3f}, "
              f"error lag-1 autocorrelation {np.corrcoef(e[:-1], e[1:])[0, 1]:.2f}")
        for k in [2, 3, 5]:
            f = np.array([m[max(0, i - k + 1):i + 1].mean() for i in range(len(m))])
            print(f"  causal mean of {k}: {rmse(f, g):.3f}")
        for a in [0.3, 0.5, 0.7]:
            b = a * a / (2 - a)
            x, v, out = m[0], 0.0, []
            for z in m:
                xp = x + v
                r = z - xp
                x, v = xp + a * r, v + b * r
                out.append(x)
            print(f"  alpha-beta, alpha {a}: {rmse(np.array(out), g):.3f}")
        for k in [1, 2, 3]:
            f = np.array([m[max(0, i - k):i + k + 1].mean() for i in range(len(m))])
            print(f"  centred mean of {2 * k + 1} (offline): {rmse(f, g):.3f}")
        if by_topic[FILTERED]:
            print(f"  recorded {FILTERED}: {rmse(series(FILTERED, name), g):.3f}")


if __name__ == "__main__":
    main()
