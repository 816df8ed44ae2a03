/* The sample tick of core/tick.h, in C: the specification, and the tick of any port that has
 * none of its own (the Uno's is avr/tick.S, checked against this one in simavr). */
#include "tick.h"

#include <stddef.h>

#include "excitation.h"
#include "hal.h"
#include "protocol.h"

tick_t dev_tick_state;
setpoint_ring_t dev_setpoints;
volatile uint8_t dev_samples[SAMPLE_RING_BYTES];
volatile uint8_t dev_underrun_bits[8];

#if defined(__AVR__)
/* a port's tick in assembly reads the state at these offsets */
#define AT(type, field, offset) \
    typedef char at_##type##_##field[offsetof(type, field) == (offset) ? 1 : -1]
AT(tick_t, period_us, 2);
AT(tick_t, phase, 4);
AT(tick_t, flags, 5);
AT(tick_t, row_pending, 6);
AT(tick_t, s_head, 7);
AT(tick_t, free_rows, 8);
AT(tick_t, ring_end, 9);
AT(tick_t, row_bytes, 10);
AT(tick_t, setpoint_at, 11);
AT(tick_t, end_fault, 12);
AT(tick_t, tick_stopped, 13);
AT(tick_t, last_count, 14);
AT(tick_t, limit, 16);
AT(tick_t, underrun_duty, 18);
AT(tick_t, overruns, 20);
AT(tick_t, underruns, 22);
AT(tick_t, end_next, 24);
AT(tick_t, loop, 28);
AT(setpoint_ring_t, lap, 128);
AT(setpoint_ring_t, next_lo, 192);
AT(setpoint_ring_t, next_hi, 194);
#endif

#ifndef HAL_TICK

/* Complete the row at s_head with its current and hand it to the main loop. */
static void publish_row(tick_t *t, uint16_t current)
{
    uint8_t head = t->s_head;
    volatile uint8_t *p = &dev_samples[head + ROW_CURRENT_OFFSET];
    p[0] = (uint8_t)current;
    p[1] = (uint8_t)(current >> 8);
    t->row_pending = 0;
    head = (uint8_t)(head + t->row_bytes);
    t->s_head = head == t->ring_end ? 0 : head;
}

int16_t dev_tick(int16_t encoder_count, uint16_t current)
{
    tick_t *t = &dev_tick_state;
    t->ticks++;
    if (t->phase != PHASE_SAMPLING) {
        return DEV_DUTY_UNCHANGED;
    }
    if (t->row_pending) { /* row k - 1 gets the current of the conversion its tick started */
        publish_row(t, current);
    }
    int16_t dcount = (int16_t)(encoder_count - t->last_count);
    t->last_count = encoder_count;

    /* the value of sample k, generated ahead by the main loop or sent by the host */
    uint8_t flags = t->flags;
    uint8_t slot = (uint8_t)dev_setpoints.next_lo & SETPOINT_SLOT_MASK; /* k mod 64 */
    int16_t value = 0;
    bool found = setpoint_take(&dev_setpoints, &value);
    uint8_t fault = FAULT_NONE;
    if (!found) {
        if (setpoint_next(&dev_setpoints) == t->end_next) {
            /* k = n_samples: the samples are over (nobody stores a value for sample n) */
            t->tick_stopped = 1;
            t->phase = PHASE_ENDED;
            return 0;
        }
        if (!(flags & TICK_STREAM)) {
            fault = FAULT_OVERRUN; /* the main loop fell a whole ring behind */
        }
    }
    if ((flags & TICK_STREAM) && !found) {
        t->underruns++;
        dev_underrun_bits[slot >> 3] |= (uint8_t)(1u << (slot & 7u));
    }
    int16_t u;
    if (!found) {
        u = t->underrun_duty;
        value = 0; /* the setpoint column of an underrun */
        speed_loop_hold(&t->loop);
    } else if (flags & TICK_CLOSED_LOOP) {
        u = speed_loop_step(&t->loop, value, dcount);
        if (t->loop.runaway) {
            fault = FAULT_RUNAWAY; /* the sample's row records the 0 it applies, then it stops */
            u = 0;
        }
    } else {
        u = duty_clamp(value, t->limit);
    }
    uint8_t free_rows = t->free_rows;
    if (free_rows == 0) {
        fault = FAULT_OVERRUN; /* the main loop fell a whole sample ring behind */
    }
    if (fault == FAULT_OVERRUN) {
        /* stop rather than lose a sample silently: output zero, the main loop reports */
        t->overruns++;
        t->end_fault = fault;
        t->tick_stopped = 1;
        t->phase = PHASE_ENDED;
        return 0;
    }
    t->free_rows = (uint8_t)(free_rows - 1u);
    uint8_t h = t->s_head;
    volatile uint8_t *p = &dev_samples[h];
    p[0] = (uint8_t)u;
    p[1] = (uint8_t)((uint16_t)u >> 8);
    p[2] = (uint8_t)dcount;
    p[3] = (uint8_t)((uint16_t)dcount >> 8);
    if (flags & TICK_SETPOINT) {
        uint8_t at = t->setpoint_at;
        p[at] = (uint8_t)value;
        p[at + 1u] = (uint8_t)((uint16_t)value >> 8);
    }
    if (flags & TICK_CURRENT) {
        t->row_pending = 1; /* its current comes at the next tick, or when the experiment ends */
    } else {
        h = (uint8_t)(h + t->row_bytes);
        t->s_head = h == t->ring_end ? 0 : h;
    }
    if (fault == FAULT_RUNAWAY) { /* sampling stops after this row */
        t->end_fault = fault;
        t->phase = PHASE_ENDED;
    }
    return u;
}

#endif
