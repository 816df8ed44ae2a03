/* The one interface between core/ and a chip: avr/hal_avr.c implements it for the ATmega328P,
 * test/fake_hal.c for the host unit tests. core/ never touches a register. */
#ifndef MOTORID_HAL_H
#define MOTORID_HAL_H

#include <stdint.h>

/* Apply a signed duty, |duty| <= DEVICE_PWM_MAX; the sign selects the bridge direction. */
void hal_pwm_set(int16_t duty);

/* Encoder position in counts (x4 quadrature), wrapping at 16 bits. */
int16_t hal_encoder_count(void);

/* Restart the sample timer: the next tick comes period_us from now, then every period_us. */
void hal_sample_timer_start(uint16_t period_us);

/* Microseconds since the last tick (including a tick that is pending but not yet handled). */
uint16_t hal_sample_timer_elapsed_us(void);

/* New bytes are in the transmit ring: make sure the UART is sending. */
void hal_tx_kick(void);

/* Called while the main loop waits for room in the transmit ring. */
void hal_tx_wait(void);

/* Disable interrupts and return the previous state / restore it. */
uint8_t hal_irq_save(void);
void hal_irq_restore(uint8_t state);

#endif
