"""tests/vectors/speed-loop-v2.txt as a C header for the AVR test (make test-avr).

Usage: python3 test/speed_loop_vectors.py VECTORS.txt OUT.h
"""

import sys


def main(src: str, out: str) -> None:
    cases, samples = [], []
    current = None
    with open(src) as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            (name, k, kp, ki, shift, limit, underrun_duty, rs, rm, r, dcount, underrun, u,
             integrator, tripped) = line.split()
            if name != current:
                if int(k) != 0:
                    raise SystemExit(f"{src}: case {name} does not start at k = 0")
                cases.append((name, len(samples), kp, ki, shift, limit, underrun_duty, rs, rm))
                current = name
            samples.append((r, dcount, u, integrator, int(underrun) | int(tripped) << 1))
    with open(out, "w") as f:
        f.write(f"/* generated from {src} by test/speed_loop_vectors.py: do not edit */\n")
        f.write(f"#define N_CASES {len(cases)}\n#define N_SAMPLES {len(samples)}\n")
        f.write("static const vector_case_t cases[N_CASES] PROGMEM = {\n")
        for name, start, kp, ki, shift, limit, ud, rs, rm in cases:
            f.write(f"    {{{start}, {kp}, {ki}, {shift}, {limit}, {ud}, {rs}, {rm}}}, /* {name} */\n")
        f.write("};\nstatic const vector_sample_t samples[N_SAMPLES] PROGMEM = {\n")
        for r, d, u, i, flags in samples:
            f.write(f"    {{{r}, {d}, {u}, {i}L, {flags}}},\n")
        f.write("};\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
