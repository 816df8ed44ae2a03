#include "setpoints.h"

#include "hal.h"

void setpoint_ring_clear(setpoint_ring_t *ring)
{
    for (uint8_t i = 0; i < SETPOINT_RING_SIZE; i++) {
        ring->lap[i] = 0;
    }
    ring->next_lo = 0;
    ring->next_hi = 0;
}

setpoint_commit_t setpoint_commit(setpoint_ring_t *ring, uint32_t k)
{
    uint8_t slot = (uint8_t)k & SETPOINT_SLOT_MASK;
    setpoint_commit_t result = SETPOINT_STORED;
    uint8_t s = hal_irq_save();
    uint32_t ahead = k - setpoint_next(ring); /* wraps to a huge value for k < next */
    if (ahead >= 0x80000000u) {
        result = SETPOINT_LATE;
    } else if (ahead >= SETPOINT_RING_SIZE) {
        result = SETPOINT_FULL;
    } else if (!(ring->lap[slot] & 0x80u)) {
        ring->lap[slot] = setpoint_lap(k);
    }
    hal_irq_restore(s);
    return result;
}

uint8_t setpoint_level(const setpoint_ring_t *ring)
{
    uint8_t n = 0;
    for (uint8_t i = 0; i < SETPOINT_RING_SIZE; i++) {
        n += (uint8_t)(ring->lap[i] >> 7);
    }
    return n;
}
