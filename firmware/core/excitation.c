#include "excitation.h"

static void restart(excitation_t *e, const excitation_params_t *p)
{
    e->j = 0;
    e->state = p->seed;
    e->count = 0;
    e->ramp_q = 0;
    e->ramp_r = 0;
}

void excitation_start(excitation_t *e, excitation_params_t *p)
{
    e->delay_left = p->delay;
    if (p->kind == EXCITATION_SQUARE) {
        /* state 1 (high) steps to (1 >> 1) ^ 2 = 2 (low), 2 steps to 1; each holds
         * clock_period samples, from high */
        p->kind = EXCITATION_PRBS;
        p->taps = 2;
        p->seed = 1;
    } else if (p->kind == EXCITATION_RAMP) {
        int32_t span = (int32_t)p->high - p->low;
        uint16_t a = (uint16_t)(span < 0 ? -span : span); /* |high - low| <= 65535 */
        e->ramp_down = span < 0;
        e->ramp_step_q = (uint16_t)(a / p->clock_period);
        e->ramp_step_r = (uint16_t)(a % p->clock_period);
    }
    restart(e, p);
}

int16_t excitation_next(excitation_t *e, const excitation_params_t *p)
{
    if (e->delay_left != 0) {
        e->delay_left--;
        return 0;
    }
    if (p->repeat != 0 && e->j == p->repeat) {
        restart(e, p);
    }
    e->j++;
    int16_t value;
    if (p->kind == EXCITATION_STEP) {
        value = p->high;
    } else if (p->kind == EXCITATION_PRBS) {
        value = (e->state & 1u) ? p->high : p->low;
        if (++e->count == p->clock_period) {
            uint16_t lsb = e->state & 1u;
            e->count = 0;
            e->state >>= 1;
            if (lsb) {
                e->state ^= p->taps;
            }
        }
    } else { /* EXCITATION_RAMP */
        /* low + trunc((high - low) * count / clock_period): between low and high */
        value = (int16_t)(e->ramp_down ? p->low - (int32_t)e->ramp_q : p->low + (int32_t)e->ramp_q);
        uint16_t cp = p->clock_period;
        if (e->count < cp) {
            e->count++;
            e->ramp_q += e->ramp_step_q;
            if (e->ramp_r >= cp - e->ramp_step_r) {
                e->ramp_r = (uint16_t)(e->ramp_r - (cp - e->ramp_step_r));
                e->ramp_q++;
            } else {
                e->ramp_r = (uint16_t)(e->ramp_r + e->ramp_step_r);
            }
        }
    }
    return value;
}
