/* Host stand-in for the chip: records what core/ asks of it (test/fake_hal.c). */
#ifndef MOTORID_FAKE_HAL_H
#define MOTORID_FAKE_HAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define FAKE_WIRE_MAX 65536u

extern int16_t fake_pwm;               /* last applied duty */
extern int16_t fake_encoder;           /* encoder count the next tick reads */
extern uint16_t fake_timer_period_us;  /* last hal_sample_timer_start() */
extern uint16_t fake_elapsed_us;       /* what hal_sample_timer_elapsed_us() returns */
extern uint8_t fake_wire[FAKE_WIRE_MAX]; /* bytes the UART sent */
extern size_t fake_wire_len;
extern unsigned fake_tx_waits;         /* times core waited for transmit room */
/* The UART sends nothing, even when core waits for it (hal_tx_wait: a character's time passes
 * and the sample timer fires on time); else it sends everything at once when core waits. */
extern bool fake_uart_stalled;
extern uint16_t fake_rx_overflows;     /* what hal_rx_overflows() returns */
extern uint16_t fake_quadrature_errors; /* what hal_quadrature_errors() returns */
extern uint16_t fake_current;          /* ADC counts at the current sensor's pin now */
extern unsigned fake_adc_starts;       /* conversions started (each samples fake_current) */
extern unsigned fake_adc_reads;        /* results read */

/* The UART sends everything in the transmit ring (as the transmit interrupt: dev_tx_pop). */
void fake_uart_drain(void);

/* One sample-timer interrupt. */
void fake_tick(void);

void fake_reset(void);

#endif
