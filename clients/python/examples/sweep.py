"""Sweeps Kp on the simulated RUB-125 rig and prints overshoot and settling time.

    python examples/sweep.py --url http://127.0.0.1:8080 [--token T]

(the URL and token also come from MUSCLE_LAB_URL and MUSCLE_LAB_TOKEN).
"""

import argparse

from muscle_lab import Client


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url")
    parser.add_argument("--token")
    parser.add_argument("--kp", type=float, nargs="+", default=[40, 60, 80, 100])
    args = parser.parse_args()
    with Client(args.url, args.token) as lab:
        base = {"muscle": "rub-125", "controller": {"kind": "pi"},
                "reference": {"kind": "step", "amplitude_deg": 5}, "duration_s": 3}
        batch = lab.sweep(base, {"controller.kp": args.kp})
        print(f"{'Kp':>8} {'overshoot %':>12} {'settling s':>11}")
        for run in sorted(batch["runs"], key=lambda r: r["params"]["controller.kp"]):
            metrics = run["metrics"]
            settling = metrics.get("settling_time_s")
            print(f"{run['params']['controller.kp']:>8.1f} {metrics.get('overshoot_pct', float('nan')):>12.2f} "
                  f"{settling if settling is not None else float('nan'):>11.3f}")


if __name__ == "__main__":
    main()
