#include "excitation.h"

#include "protocol.h"

int16_t excitation_next(excitation_t *e)
{
    int16_t duty = 0;
    if (e->k >= e->delay) {
        if (e->kind == EXCITATION_STEP) {
            duty = e->level;
        } else {
            duty = (e->state & 1u) ? e->high : e->low;
            if (++e->clock_count == e->clock_period) {
                uint16_t lsb = e->state & 1u;
                e->clock_count = 0;
                e->state >>= 1;
                if (lsb) {
                    e->state ^= e->taps;
                }
            }
        }
    }
    e->k++;
    return duty_clamp(duty, e->limit);
}
