/* The device side of protocol v2: commands, the experiment state machine (open and closed
 * loop, generated and host-streamed inputs, fixed length and continuous), sample blocks with
 * the optional current and setpoint columns, host-silence watchdog and limits. Portable C99;
 * the chip is reached through hal.h. */
#ifndef MOTORID_DEVICE_H
#define MOTORID_DEVICE_H

#include <stdbool.h>
#include <stdint.h>

/* Calibration reported in INFO; set them for your hardware with make variables. The
 * defaults here are the Makefile's, for a build without it. The chip's own figures (clock,
 * full-scale duty, sample periods, ADC resolution) come from the port's hal_port.h
 * (core/hal.h). */
#ifndef DEVICE_ENCODER_CPR
#define DEVICE_ENCODER_CPR 4000u /* counts per revolution after x4 decoding */
#endif
#ifndef DEVICE_SUPPLY_MV
#define DEVICE_SUPPLY_MV 12000u /* H-bridge supply */
#endif
/* The current sensor (make CURRENT_SENSE, CURRENT_MV_PER_A, CURRENT_ZERO_MV, CURRENT_REF_MV):
 * 0 none (no current channel is offered), 1 bidirectional, 2 magnitude only. */
#ifndef DEVICE_CURRENT_SENSE
#define DEVICE_CURRENT_SENSE 0u
#endif
#ifndef DEVICE_CURRENT_MV_PER_A
#define DEVICE_CURRENT_MV_PER_A 185u /* sensitivity, mV per A (an ACS712-05B) */
#endif
#ifndef DEVICE_CURRENT_ZERO_MV
#define DEVICE_CURRENT_ZERO_MV 2500 /* sensor output at 0 A, mV */
#endif
#ifndef DEVICE_CURRENT_REF_MV
#define DEVICE_CURRENT_REF_MV 5000u /* ADC reference, mV (an Uno's AVcc) */
#endif
#if DEVICE_CURRENT_SENSE > 2
#error "CURRENT_SENSE must be 0 (none), 1 (bidirectional) or 2 (magnitude only)"
#endif
#if DEVICE_CURRENT_MV_PER_A < 1 || DEVICE_CURRENT_MV_PER_A > 65535 || DEVICE_CURRENT_REF_MV < 1 \
    || DEVICE_CURRENT_REF_MV > 65535 || DEVICE_CURRENT_ZERO_MV < -32768 \
    || DEVICE_CURRENT_ZERO_MV > 32767
#error "CURRENT_MV_PER_A and CURRENT_REF_MV must be 1 .. 65535, CURRENT_ZERO_MV -32768 .. 32767"
#endif

#define DEVICE_IDLE_PERIOD_US 1000u  /* timer tick while no experiment runs */
#define FW_VERSION_MAJOR 0u
#define FW_VERSION_MINOR 2u
#define FW_VERSION_PATCH 0u

/* Power-on: output zero, idle; reset_fault is latched for the next HELLO (0 for none). */
void dev_init(uint8_t reset_fault);

/* Main loop: one received byte. */
void dev_rx_byte(uint8_t byte);

/* Main loop: host-silence watchdog, sample blocks, end of experiment. */
void dev_poll(void);

/* True when the main loop has nothing to do until the next interrupt. Call with
 * interrupts disabled (the sleep decision must not race an interrupt). */
bool dev_idle(void);


#endif
