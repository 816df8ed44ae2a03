"""Write the host's PRBS and step duty sequences for the firmware's host tests.

Each line: ``kind order taps seed clock_period delay low high n u0 u1 ... u(n-1)`` where the
duties come from :mod:`motorid.signals` (the definition the firmware must match bit for bit).
Usage: ``python3 prbs_vectors.py OUT``.
"""

import sys

from motorid.signals import PRBS, PRBS_TAPS, Step

PWM_MAX = 256  # supply_voltage = pwm_max: one volt is one duty count


def main(path: str) -> None:
    lines = []
    cases = [(order, 1, 1, 0, -200, 200, 3 * 2**order) for order in range(2, 13)]
    cases += [(13, 1, 1, 0, -50, 75, 9000), (14, 7, 1, 3, -256, 256, 4000),
              (15, 0x1234, 3, 10, 0, 128, 3000), (16, 0xACE1, 5, 2, -100, 100, 5000),
              (7, 99, 4, 17, -3, 250, 1500)]
    for order, seed, clock, delay, low, high, n in cases:
        u = PRBS(high=high, low=low, order=order, clock_period=clock, seed=seed,
                 delay=delay).duty(n, PWM_MAX, PWM_MAX)
        lines.append(f"prbs {order} {PRBS_TAPS[order]} {seed} {clock} {delay} {low} {high} {n} "
                     + " ".join(str(int(v)) for v in u))
    for level, delay, n in [(100, 1, 32), (-256, 0, 40), (37, 25, 60)]:
        u = Step(amplitude=level, delay=delay).duty(n, PWM_MAX, PWM_MAX)
        lines.append(f"step 0 0 0 0 {delay} 0 {level} {n} " + " ".join(str(int(v)) for v in u))
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(sys.argv[1])
