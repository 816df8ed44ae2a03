/* The closed-loop PI speed controller of docs/protocol.md section 3, in exact integer
 * arithmetic (motorid/speed_loop.py is the same arithmetic in Python; tests/vectors holds
 * cases both must reproduce). Per sample, with the setpoint r and the error in 1/16 encoder
 * count per period:
 *
 *   e     = sat16(r - 16 dcount)
 *   p     = kp e                          (i32)
 *   I_new = sat32(I + ki e)
 *   v     = sat32(p + I_new) >> shift      (arithmetic: floor)
 *   u     = clamp(v, -limit, +limit)
 *   I     = I_new unless v is beyond the limit on the side e pushes it (anti-windup)
 *
 * and, when runaway_samples > 0, runaway detection: a sample is saturated toward the error
 * when |u| = limit and sign(u) = sign(e) != 0. A run of such samples remembers |e| at its
 * first sample (e0); from the run's runaway_samples-th sample on, a sample with
 * |e| > e0 + 16 margin is a runaway (the measured speed moves away from the setpoint at
 * full drive). Any other sample, and an underrun (speed_loop_hold), ends the run.
 *
 * speed_loop_step() is C (core/speed_loop.c); a port may replace it with its own (its
 * hal_port.h defines HAL_SPEED_LOOP_STEP): the Uno's is avr/speed_loop.S, checked against the
 * same vectors in simavr. The layout below is fixed for that reason: AVR offsets in the
 * comments.
 */
#ifndef MOTORID_SPEED_LOOP_H
#define MOTORID_SPEED_LOOP_H

#include <stdbool.h>
#include <stdint.h>

/* What CONTROL sets. */
typedef struct {
    int16_t kp;                /*  0: >= 0 */
    int16_t ki;                /*  2: >= 0 */
    uint8_t shift;             /*  4: 0..15 */
    uint8_t flags;             /*  5: reserved, 0 */
    uint16_t runaway_samples;  /*  6: 0: no runaway detection */
    uint16_t runaway_margin;   /*  8: counts per period */
} speed_gains_t;

typedef struct {
    speed_gains_t gains;       /*  0 */
    uint16_t run;              /* 10: saturated samples in the current run, up to
                                      runaway_samples */
    uint8_t runaway;           /* 12: set by the sample that detected a runaway */
    uint8_t scale;             /* 13: 2^(8 - shift % 8), 0 when shift % 8 == 0 */
    int16_t limit;             /* 14: the experiment's duty limit, >= 0 */
    int32_t integral;          /* 16: I */
    int32_t top;               /* 20: limit << shift: sat32(p + I_new) >= top, u = limit */
    int32_t bottom;            /* 24: (1 - limit) << shift: below it, u = -limit */
    int32_t above;             /* 28: (limit + 1) << shift: from it on, v > limit */
    int32_t below;             /* 32: -limit << shift: below it, v < -limit */
    uint16_t run_bound;        /* 36: e0 + 16 margin of the current run */
    uint8_t detect;            /* 38: a runaway can be detected: runaway_samples != 0,
                                      limit != 0 and 16 margin < 32768 (else |e| <= 32768
                                      never exceeds e0 + 16 margin) */
} speed_loop_t;

/* Start an experiment with the gains in s->gains: I = 0, no run. 0 <= limit <= 32767. */
void speed_loop_start(speed_loop_t *s, int16_t limit);

/* One sample: the duty u for setpoint r and measured count difference dcount. Sets
 * s->runaway when this sample detects a runaway. */
int16_t speed_loop_step(speed_loop_t *s, int16_t r, int16_t dcount);

/* A sample without a setpoint (a STREAM underrun): the loop is bypassed, I is held, and a
 * runaway run is broken off. */
static inline void speed_loop_hold(speed_loop_t *s)
{
    s->run = 0;
}

#endif
