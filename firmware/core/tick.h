/* The sample tick's state, shared by the tick (core/tick.c, or a port's own, e.g. the Uno's
 * avr/tick.S) and the main loop (core/device.c).
 *
 * At every tick of an experiment (phase SAMPLING), for sample k:
 *   1. the row of sample k - 1, if it waits for its current (row_pending), gets the current of
 *      the conversion its tick started and goes to the main loop (s_head moves on);
 *   2. dcount = encoder count - last_count;
 *   3. the value of sample k is taken from the setpoint ring (core/setpoints.h), where the main
 *      loop generated it ahead or the host sent it. Not there: at k = n_samples the tick ends
 *      sampling (returns 0, tick_stopped); a STREAM sample is an underrun (counted, bit k mod
 *      64 of the underrun bits set, the duty is underrun_duty, the setpoint column 0, the loop
 *      held); a generated one means the main loop fell a ring behind (FAULT_OVERRUN). The
 *      main loop clears the underrun bits as it sends the rows: a slot's bit is clear by the
 *      time its sample comes (the sample ring holds fewer than 64 rows);
 *   4. u = the speed loop's duty for the setpoint (closed loop) or the value clamped to
 *      +-limit (open loop); a runaway is FAULT_RUNAWAY, and u is 0;
 *   5. no free row (free_rows 0): FAULT_OVERRUN. An overrun stops sampling (phase ENDED, the
 *      tick returns duty 0, end_fault and tick_stopped set) without a row for sample k;
 *   6. else the row (u, dcount, [current], [setpoint]) goes into the sample ring at s_head:
 *      to the main loop at once, or at the next tick with the current column (or when the
 *      experiment ends: the main loop waits for the conversion);
 *   7. after a runaway's row, sampling stops (phase ENDED, end_fault set);
 *   8. the tick returns u, which the port applies at once.
 * Any tick first counts itself in ticks.
 *
 * The layout is fixed (AVR offsets in the comments; checked in core/tick.c): a port's tick in
 * assembly reads it by offset.
 */
#ifndef MOTORID_TICK_H
#define MOTORID_TICK_H

#include <stdint.h>

#include "setpoints.h"
#include "speed_loop.h"

/* Experiment phase, written by the main loop and the sample tick. */
enum {
    PHASE_IDLE = 0,   /* no experiment; output zero */
    PHASE_SAMPLING,   /* the tick applies u[k] and records its row */
    PHASE_ENDED       /* sampling over; the main loop drains rows, sends DONE */
};

/* What the experiment's tick does, from RUN. */
enum {
    TICK_CLOSED_LOOP = 0x01, /* the value is the speed setpoint of the PI loop */
    TICK_STREAM = 0x02,      /* the values come from the host (underruns are counted) */
    TICK_CURRENT = 0x04,     /* current column: row k is complete at tick k + 1 */
    TICK_SETPOINT = 0x08     /* setpoint column */
};

/* A row in the sample ring is its bytes on the wire: i16 u, i16 dcount, [u16 current],
 * [i16 setpoint], little-endian. Rows never straddle the ring's end. */
#define ROW_CURRENT_OFFSET 4u
#define SAMPLE_RING_BYTES 256u /* 63, 41 or 31 rows of 4, 6 or 8 bytes (one row stays empty) */

typedef struct {
    volatile uint16_t ticks;        /*  0: ticks since the main loop last counted them into the
                                           device clock (core/device.c) */
    uint16_t period_us;             /*  2 */
    volatile uint8_t phase;         /*  4: PHASE_* */
    uint8_t flags;                  /*  5: TICK_* */
    volatile uint8_t row_pending;   /*  6: the row at s_head waits for its current */
    volatile uint8_t s_head;        /*  7: where the next row goes (the tick's) */
    volatile uint8_t free_rows;     /*  8: rows the tick may still write; the main loop gives
                                           them back, with interrupts disabled, as it sends */
    uint8_t ring_end;               /*  9: 252 for 6-byte rows, 0 (256) for 4 and 8 */
    uint8_t row_bytes;              /* 10: 4, 6 or 8 */
    uint8_t setpoint_at;            /* 11: the setpoint column's offset in a row: 4 or 6 */
    volatile uint8_t end_fault;     /* 12: FAULT_* the tick stopped on */
    volatile uint8_t tick_stopped;  /* 13: the tick ended sampling (its last take, no row) */
    int16_t last_count;             /* 14: encoder count at the last sample */
    int16_t limit;                  /* 16: every applied duty is within +-limit */
    int16_t underrun_duty;          /* 18: within +-limit */
    volatile uint16_t overruns;     /* 20 */
    volatile uint16_t underruns;    /* 22 */
    uint32_t end_next;              /* 24: the ring's next after the take of sample n_samples
                                           (n_samples + 1; continuous: 0, after 2^32) */
    speed_loop_t loop;              /* 28 */
} tick_t;

/* Shared with the tick, by name (a port's tick in assembly refers to them). */
extern tick_t dev_tick_state;
extern setpoint_ring_t dev_setpoints;
extern volatile uint8_t dev_samples[SAMPLE_RING_BYTES];
extern volatile uint8_t dev_underrun_bits[8]; /* STREAM: bit k mod 64 set when sample k underran,
                                                 until the main loop sends row k */

#endif
