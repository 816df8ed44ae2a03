/* The one interface between core/ and a chip: avr/ implements it for the ATmega328P, test/
 * fakes it on the host. core/ never touches a register. Three parts:
 *
 *   - the port's constants: the port's own hal_port.h, found on the include path
 *     (avr/hal_port.h for the Uno, test/hal_port.h for the host tests);
 *   - calls down, hal_*: the port implements them, core calls them from the main loop;
 *   - calls up, dev_*: core implements them, the port's interrupts call them. They are the
 *     only way an interrupt reaches core's state.
 */
#ifndef MOTORID_HAL_H
#define MOTORID_HAL_H

#include <stdint.h>

/* ---- the port's constants -------------------------------------------------------------
 * hal_port.h defines, as integer constants the preprocessor can evaluate:
 *   HAL_CLOCK_HZ              CPU clock, reported in INFO
 *   HAL_PWM_MAX               full-scale duty: |duty| = HAL_PWM_MAX applies the whole supply
 *   HAL_SAMPLE_PERIOD_MIN_US  shortest sample period the port sustains (interrupt and link)
 *   HAL_SAMPLE_PERIOD_MAX_US  longest period the sample timer can count (<= 65535)
 *   HAL_ADC_BITS              resolution of the current channel's ADC, reported in INFO
 *   HAL_UART_CHARACTER_US     one character on the link, microseconds (rounded up)
 *   HAL_ROM, hal_rom_byte(p)  where constant tables live (flash on the Uno) and how to read
 *                             one byte of them
 * and nothing core must not see: hal_port.h includes no chip header. */
#include "hal_port.h"

#if !defined(HAL_CLOCK_HZ) || !defined(HAL_PWM_MAX) || !defined(HAL_SAMPLE_PERIOD_MIN_US) \
    || !defined(HAL_SAMPLE_PERIOD_MAX_US) || !defined(HAL_ADC_BITS) || !defined(HAL_UART_CHARACTER_US)
#error "hal_port.h must define HAL_CLOCK_HZ, HAL_PWM_MAX, HAL_SAMPLE_PERIOD_MIN_US/MAX_US, HAL_ADC_BITS and HAL_UART_CHARACTER_US"
#endif
#if !defined(HAL_ROM) || !defined(hal_rom_byte)
#error "hal_port.h must define HAL_ROM and hal_rom_byte(p)"
#endif
#if HAL_ADC_BITS < 1 || HAL_ADC_BITS > 16
#error "hal_port.h: HAL_ADC_BITS must be 1 .. 16"
#endif
#if HAL_SAMPLE_PERIOD_MAX_US > 65535u || HAL_SAMPLE_PERIOD_MIN_US > HAL_SAMPLE_PERIOD_MAX_US
#error "hal_port.h: the sample period range must lie within 1 .. 65535 us"
#endif

/* ---- calls down: the port implements these -------------------------------------------- */

/* Apply a signed duty, |duty| <= HAL_PWM_MAX; the sign selects the bridge direction. */
void hal_pwm_set(int16_t duty);

/* The current channel: the result, in ADC counts (0 .. 2^HAL_ADC_BITS - 1), of the
 * conversion the last sample tick started (see dev_tick), waiting for it to end if it has
 * not. */
uint16_t hal_current_read(void);

/* Encoder position in counts (x4 quadrature), wrapping at 16 bits. */
int16_t hal_encoder_count(void);

/* Restart the sample timer: the next tick comes period_us from now, then every period_us.
 * HAL_SAMPLE_PERIOD_MIN_US <= period_us <= HAL_SAMPLE_PERIOD_MAX_US. */
void hal_sample_timer_start(uint16_t period_us);

/* Microseconds since the last tick (including a tick that is pending but not yet handled). */
uint16_t hal_sample_timer_elapsed_us(void);

/* New bytes are in the transmit ring: make sure the UART is sending (it calls dev_tx_pop). */
void hal_tx_kick(void);

/* Called while the main loop waits for room in the transmit ring. */
void hal_tx_wait(void);

/* Disable interrupts and return the previous state / restore it. Both are compiler barriers:
 * what core wrote before hal_irq_restore() is in memory when an interrupt can next run. */
uint8_t hal_irq_save(void);
void hal_irq_restore(uint8_t state);

/* Received bytes the port discarded because its receive ring was full, since power-on,
 * wrapping at 16 bits. The frame they belonged to then fails its CRC. */
uint16_t hal_rx_overflows(void);

/* Encoder changes the port could not decode, since power-on, wrapping at 16 bits: both
 * channels had changed at once (the interrupt came a whole quadrature step late), so two
 * counts were lost and the position is off by two from then on. */
uint16_t hal_quadrature_errors(void);

/* ---- calls up: core implements these, the port's interrupts call them ----------------- */

/* Sample-timer interrupt. At every tick the port reads the encoder count and the current
 * channel's last conversion (started at the previous tick; the port's shortest sample period
 * is longer than a conversion), starts the next conversion, then calls dev_tick() with both
 * and applies the duty it returns at once, as hal_pwm_set() does, unless it is
 * DEV_DUTY_UNCHANGED. (The duty goes back to the port rather than through hal_pwm_set() so
 * that the interrupt can set the pins without a call.) */
#define DEV_DUTY_UNCHANGED INT16_MIN
int16_t dev_tick(int16_t encoder_count, uint16_t current);

/* Transmit interrupt: the next byte for the UART, or -1 when the transmit ring is empty
 * (the port then stops the interrupt until the next hal_tx_kick()). */
int16_t dev_tx_pop(void);

/* The transmit ring dev_tx_pop() takes from (core/frame.h's tx_ring_t: the main loop writes
 * data and then head; the taker reads data[tail] while tail != head and moves tail). A port
 * whose transmit interrupt is in assembly may take from it directly, as the Uno's does
 * (avr/frame_put.S). */
struct tx_ring;
extern struct tx_ring dev_tx_ring;

#endif
