/* Excitations a device generates itself (docs/protocol.md, RUN v2), bit for bit as
 * motorid/signals.py defines them. With j = k - delay (value 0 while j < 0) and, when repeat
 * R > 0, j taken modulo R (the generator restarts from its initial state at every j = 0):
 *
 *   STEP    high
 *   PRBS    high if the LFSR state's bit 0 is set, else low; the right-shift Galois LFSR
 *           (mask taps) starts at seed and steps after every clock_period samples
 *   SQUARE  high if (j / clock_period) % 2 == 0, else low: the PRBS of the two-state LFSR
 *           (seed 1, taps 2: 1 -> 2 -> 1 ...)
 *   RAMP    low + ((high - low) * min(j, clock_period)) / clock_period, C99 division
 *           (truncating toward zero)
 *
 * The values are duty counts in open loop and setpoints in closed loop; the device clamps
 * duties, not this module. No division and no multiplication per sample: the ramp keeps
 * quotient and remainder as it goes.
 */
#ifndef MOTORID_EXCITATION_H
#define MOTORID_EXCITATION_H

#include <stdint.h>

#include "protocol.h"

typedef struct {
    uint16_t delay_left;   /* samples of the delay still to come */
    uint32_t j;            /* samples since the last (re)start */
    uint16_t state;        /* PRBS LFSR */
    uint16_t count;        /* PRBS samples since the last LFSR step; RAMP samples so far (up to
                              clock_period) */
    uint16_t ramp_q;       /* RAMP: floor(|high - low| * count / clock_period) */
    uint16_t ramp_r;       /* RAMP: the remainder, < clock_period */
    uint16_t ramp_step_q;  /* RAMP: |high - low| / clock_period */
    uint16_t ramp_step_r;  /* RAMP: |high - low| % clock_period */
    uint8_t ramp_down;     /* RAMP: high < low */
} excitation_t;

/* Start at sample 0 with the parameters p (kind STEP, PRBS, SQUARE or RAMP; clock_period
 * >= 1 but for STEP); it divides once, for the ramp. A SQUARE becomes the PRBS it is: its
 * kind, taps and seed in p are rewritten. */
void excitation_start(excitation_t *e, excitation_params_t *p);

/* Value of the next sample (k = 0, 1, 2, ...) of the excitation with parameters p. */
int16_t excitation_next(excitation_t *e, const excitation_params_t *p);

/* Clamp a duty to +-limit (limit >= 0). */
static inline int16_t duty_clamp(int16_t duty, int16_t limit)
{
    if (duty > limit) {
        return limit;
    }
    if (duty < -limit) {
        return (int16_t)-limit;
    }
    return duty;
}

#endif
