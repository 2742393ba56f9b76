"""Sweeps Kp on the simulated RUB-125 rig and prints overshoot and settling time.

    python examples/sweep.py --url http://127.0.0.1:8080 [--token T]

(the URL and token also come from MUSCLE_LAB_URL and MUSCLE_LAB_TOKEN).

A run with no settling time (θ never stays within ±2 % of the step; the API leaves
`settling_time_s` out, the client gives None) reads "never settled" rather than nan, one the server
does not count as settled (`settled` false) "not settled", and one still swinging at the end
"oscillates at F Hz". Overshoot is measured on the encoder, whose resolution is one count
(360° / 10,000 = 0.036°), so on a 5° step it moves in steps of 0.036 / 5 = 0.72 %: gains a little
apart often show the same overshoot. That note goes to stderr, the table to stdout.
"""

import argparse
import sys

from muscle_lab import Client

ENCODER_COUNT_DEG = 360 / 10_000
"""One encoder count (rt-core's ENCODER_COUNTS_PER_REV: 10,000 counts per revolution)."""


def settling(metrics: dict) -> str:
    """The settling time in seconds, or why there is none."""
    oscillation = metrics.get("sustained_oscillation")
    if oscillation:
        return f"oscillates at {oscillation['frequency_hz']:.1f} Hz"
    if metrics.get("settling_time_s") is None:
        return "never settled"
    if metrics.get("settled") is False:
        return "not settled"
    return f"{metrics['settling_time_s']:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url")
    parser.add_argument("--token")
    parser.add_argument("--kp", type=float, nargs="+", default=[40, 60, 80, 100])
    parser.add_argument("--amplitude", type=float, default=5, help="the step, degrees (default 5)")
    args = parser.parse_args()
    with Client(args.url, args.token) as lab:
        base = {"muscle": "rub-125", "controller": {"kind": "pi"},
                "reference": {"kind": "step", "amplitude_deg": args.amplitude}, "duration_s": 3}
        batch = lab.sweep(base, {"controller.kp": args.kp})
        print(f"{'Kp':>8} {'overshoot %':>12} {'settling s':>21}")
        for run in sorted(batch["runs"], key=lambda r: r["params"]["controller.kp"]):
            metrics = run["metrics"]
            overshoot = metrics.get("overshoot_pct")
            print(f"{run['params']['controller.kp']:>8.1f} {'-' if overshoot is None else f'{overshoot:.2f}':>12} "
                  f"{settling(metrics):>21}")
        step = ENCODER_COUNT_DEG / abs(args.amplitude) * 100
        print(f"(overshoot moves in steps of {step:.2f} %: one encoder count, {ENCODER_COUNT_DEG}°, "
              f"of a {args.amplitude:g}° step)", file=sys.stderr)


if __name__ == "__main__":
    main()
