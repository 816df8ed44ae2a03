/* The device side of protocol v1: commands, the experiment state machine, sample blocks,
 * host-silence watchdog and limits. Portable C99; the chip is reached through hal.h. */
#ifndef MOTORID_DEVICE_H
#define MOTORID_DEVICE_H

#include <stdbool.h>
#include <stdint.h>

/* Calibration reported in INFO; set them for your hardware with make variables. The
 * defaults here are the Makefile's (ENCODER_CPR, SUPPLY_MV), for a build without it. The
 * chip's own figures (clock, full-scale duty, sample periods) come from the port's
 * hal_port.h (core/hal.h). */
#ifndef DEVICE_ENCODER_CPR
#define DEVICE_ENCODER_CPR 4000u /* counts per revolution after x4 decoding */
#endif
#ifndef DEVICE_SUPPLY_MV
#define DEVICE_SUPPLY_MV 12000u /* H-bridge supply */
#endif
#define DEVICE_IDLE_PERIOD_US 1000u  /* timer tick while no experiment runs */
#define FW_VERSION_MAJOR 0u
#define FW_VERSION_MINOR 1u
#define FW_VERSION_PATCH 0u

#define SAMPLE_RING_SIZE 64u /* samples between the timer interrupt and the main loop */

/* Power-on: output zero, idle; reset_fault is latched for the next HELLO (0 for none). */
void dev_init(uint8_t reset_fault);

/* Main loop: one received byte. */
void dev_rx_byte(uint8_t byte);

/* Main loop: host-silence watchdog, sample blocks, end of experiment. */
void dev_poll(void);

/* True when the main loop has nothing to do until the next interrupt. Call with
 * interrupts disabled (the sleep decision must not race an interrupt). */
bool dev_idle(void);

/* Counters for diagnostics and tests, since power-on. */
typedef struct {
    uint16_t rx_bad_crc;
    uint16_t rx_bad_frame; /* COBS error, too short, too long */
} dev_counters_t;
extern dev_counters_t dev_counters;

/* What the port counted during the current (or last) experiment: the difference of its
 * counters (core/hal.h) from RUN on, both zero while it runs and set when it ends, just
 * before DONE. Protocol v1's DONE does not carry them. */
typedef struct {
    uint16_t rx_overflows;      /* received bytes dropped, from RUN to DONE */
    uint16_t quadrature_errors; /* encoder changes not decoded, from RUN to the end of sampling */
} dev_experiment_counters_t;
extern dev_experiment_counters_t dev_experiment_counters;

#endif
