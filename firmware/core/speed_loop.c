#include "speed_loop.h"

#include <stddef.h>

#include "hal.h"
#include "protocol.h"

#if defined(__AVR__)
/* avr/speed_loop.S reads the struct at these offsets */
#define AT(field, offset) typedef char at_##field[offsetof(speed_loop_t, field) == (offset) ? 1 : -1]
AT(run, 10);
AT(runaway, 12);
AT(scale, 13);
AT(limit, 14);
AT(integral, 16);
AT(top, 20);
AT(bottom, 24);
AT(above, 28);
AT(below, 32);
AT(run_bound, 36);
AT(detect, 38);
#endif

void speed_loop_start(speed_loop_t *s, int16_t limit)
{
    const speed_gains_t *gains = &s->gains;
    uint8_t shift = gains->shift;
    uint16_t unit = (uint16_t)(1u << shift);
    int32_t top = (int32_t)((uint32_t)limit << shift);
    s->limit = limit;
    s->integral = 0;
    s->top = top;                  /* limit << shift */
    s->above = top + unit;         /* (limit + 1) << shift */
    s->below = -top;               /* -limit << shift */
    s->bottom = unit - top;        /* (1 - limit) << shift */
    s->scale = (shift & 7u) ? (uint8_t)(1u << (8u - (shift & 7u))) : 0u;
    s->runaway = 0;
    s->run = 0;
    s->run_bound = 0;
    s->detect = gains->runaway_samples != 0 && limit != 0 && gains->runaway_margin < 2048u;
}

#ifndef HAL_SPEED_LOOP_STEP

/* a + b saturated to i32, from the sign of the wrapped sum */
static int32_t add_sat32(int32_t a, int32_t b)
{
    int32_t sum = (int32_t)((uint32_t)a + (uint32_t)b);
    if ((a ^ sum) & (b ^ sum) & INT32_MIN) { /* both operands differ in sign from the sum */
        return a < 0 ? INT32_MIN : INT32_MAX;
    }
    return sum;
}

/* x >> shift, arithmetic (floor) */
static int32_t shift_floor(int32_t x, uint8_t shift)
{
    return x >= 0 ? x >> shift : -(int32_t)((-(int64_t)x - 1) >> shift) - 1;
}

int16_t speed_loop_step(speed_loop_t *s, int16_t r, int16_t dcount)
{
    int32_t error = (int32_t)r - (int32_t)dcount * (1 << SPEED_SHIFT);
    int16_t e = error > INT16_MAX ? INT16_MAX : (error < INT16_MIN ? INT16_MIN : (int16_t)error);
    int32_t p = (int32_t)s->gains.kp * e;
    int32_t integral = add_sat32(s->integral, (int32_t)s->gains.ki * e);
    int32_t v = shift_floor(add_sat32(p, integral), s->gains.shift);
    int16_t limit = s->limit;
    int16_t u;
    bool hold = false; /* anti-windup: v beyond the limit on the side e pushes it */
    if (v > limit) {
        u = limit;
        hold = e > 0;
    } else if (v < -limit) {
        u = (int16_t)-limit;
        hold = e < 0;
    } else {
        u = (int16_t)v;
    }
    if (!hold) {
        s->integral = integral;
    }

    /* runaway: |u| = limit with the sign of e != 0 (v may equal the limit exactly); detect
     * implies 16 margin < 32768, so e0 + 16 margin fits 16 bits */
    if (s->detect) {
        bool toward = (u == limit && e > 0) || (u == (int16_t)-limit && e < 0);
        if (!toward) {
            s->run = 0;
        } else {
            uint16_t size = (uint16_t)(e < 0 ? -(int32_t)e : e);
            if (s->run == 0) {
                s->run_bound = (uint16_t)(size + s->gains.runaway_margin * (1u << SPEED_SHIFT));
            }
            if (s->run < s->gains.runaway_samples) {
                s->run++;
            }
            if (s->run == s->gains.runaway_samples && size > s->run_bound) {
                s->runaway = 1;
            }
        }
    }
    return u;
}

#endif
