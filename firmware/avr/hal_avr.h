/* ATmega328P (Arduino Uno) board: pins, and what main.c needs beyond core/hal.h.
 *
 *   D6  PD6 OC0A  PWM to the H-bridge (TB6612FNG PWMA / L298N ENA), Timer0 fast PWM
 *   D7  PD7       direction 1 (AIN1 / IN1)
 *   D8  PB0       direction 2 (AIN2 / IN2)
 *   D2  PD2 INT0  encoder channel A
 *   D3  PD3 INT1  encoder channel B
 *   A0  PC0 ADC0  current sensor output (0 .. 5 V, AVcc reference)
 *   D0/D1         UART0 to the USB serial bridge (/dev/ttyACM0)
 */
#ifndef MOTORID_HAL_AVR_H
#define MOTORID_HAL_AVR_H

#include <stdbool.h>
#include <stdint.h>

/* Pins, PWM, encoder, sample timer, UART; output zero. */
void hal_init(void);

/* Next received byte, or -1 when none is waiting. */
int16_t hal_rx_byte(void);

/* True when no received byte is waiting. */
bool hal_rx_empty(void);

#endif
