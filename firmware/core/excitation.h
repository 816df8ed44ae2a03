/* Excitation a device generates itself: step and the PRBS of motorid/signals.py, bit for bit. */
#ifndef MOTORID_EXCITATION_H
#define MOTORID_EXCITATION_H

#include <stdint.h>

typedef struct {
    uint8_t kind;          /* EXCITATION_STEP or EXCITATION_PRBS */
    uint16_t delay;        /* samples at duty 0 first */
    int16_t level;         /* STEP duty */
    uint16_t taps;         /* PRBS right-shift Galois feedback mask */
    uint16_t state;        /* PRBS LFSR state, starts at the seed */
    uint16_t clock_period; /* PRBS samples per LFSR step */
    uint16_t clock_count;  /* PRBS samples since the last LFSR step */
    int16_t low, high;     /* PRBS duty while bit 0 is 0 / 1 */
    int16_t limit;         /* every duty is clamped to +-limit */
    uint16_t k;            /* index of the next sample */
} excitation_t;

/* Duty of the next sample (k = 0, 1, 2, ...), already clamped to +-limit. */
int16_t excitation_next(excitation_t *e);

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
