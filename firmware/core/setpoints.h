/* The ring of host-streamed setpoints (SETPOINTS, docs/protocol.md): the value of sample k
 * lives in slot k mod SETPOINT_RING_SIZE, with a lap byte that says which sample it is for.
 *
 * The main loop stores values (setpoint_stage(), then setpoint_commit() once the frame's CRC
 * is known); the sample interrupt takes the value of each sample at its instant
 * (setpoint_take()) and empties the slot, found or not. A slot is written only while it is
 * empty, and committed only for a sample in [next, next + SETPOINT_RING_SIZE) with
 * interrupts off, so every committed value is taken by its own sample: no value is ever
 * applied to another sample, however long the host stays away.
 */
#ifndef MOTORID_SETPOINTS_H
#define MOTORID_SETPOINTS_H

#include <stdbool.h>
#include <stdint.h>

#define SETPOINT_RING_LOG2 6u
#define SETPOINT_RING_SIZE (1u << SETPOINT_RING_LOG2) /* INFO.setpoint_buffer */
#define SETPOINT_SLOT_MASK (SETPOINT_RING_SIZE - 1u)

typedef struct {
    volatile int16_t value[SETPOINT_RING_SIZE];
    volatile uint8_t lap[SETPOINT_RING_SIZE]; /* 0x80 | (k / SIZE) mod 128 for sample k; 0 empty */
    volatile uint16_t next_lo, next_hi; /* the next sample the interrupt takes (16-bit halves:
                                           cheaper to count on an 8-bit CPU); its slot and lap
                                           byte follow from next_lo */
} setpoint_ring_t;

/* The lap byte of sample k. */
static inline uint8_t setpoint_lap(uint32_t k)
{
    return (uint8_t)(0x80u | ((uint8_t)(k >> SETPOINT_RING_LOG2) & 0x7Fu));
}

/* The next sample the interrupt takes. Call with interrupts disabled (or from it). */
static inline uint32_t setpoint_next(const setpoint_ring_t *ring)
{
    return ((uint32_t)ring->next_hi << 16) | ring->next_lo;
}

/* Empty the ring; the next sample is 0. Interrupts must not take meanwhile. */
void setpoint_ring_clear(setpoint_ring_t *ring);

/* Main loop: write value into sample k's slot, not yet visible, if the slot is empty. */
static inline void setpoint_stage(setpoint_ring_t *ring, uint32_t k, int16_t value)
{
    uint8_t slot = (uint8_t)k & SETPOINT_SLOT_MASK;
    if (!(ring->lap[slot] & 0x80u)) {
        ring->value[slot] = value;
    }
}

typedef enum {
    SETPOINT_STORED = 0, /* sample k will find it (or already would) */
    SETPOINT_LATE = 1,   /* sample k has been applied */
    SETPOINT_FULL = 2    /* sample k is SETPOINT_RING_SIZE or more ahead of the next */
} setpoint_commit_t;

/* Main loop: make the staged value of sample k visible (disables interrupts briefly). */
setpoint_commit_t setpoint_commit(setpoint_ring_t *ring, uint32_t k);

/* Main loop: values stored for samples not yet applied. */
uint8_t setpoint_level(const setpoint_ring_t *ring);

/* Sample interrupt: the value of the next sample into *value and true, or false (an
 * underrun); the slot is emptied either way and the ring moves on by one sample. */
static inline bool setpoint_take(setpoint_ring_t *ring, int16_t *value)
{
    uint16_t k = ring->next_lo;
    uint8_t slot = (uint8_t)k & SETPOINT_SLOT_MASK;
    bool found = ring->lap[slot] == setpoint_lap(k);
    if (found) {
        *value = ring->value[slot];
    }
    ring->lap[slot] = 0;
    k++;
    ring->next_lo = k;
    if (k == 0) {
        ring->next_hi++;
    }
    return found;
}

#endif
