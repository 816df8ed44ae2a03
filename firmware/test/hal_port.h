/* The host fake's constants (see core/hal.h). They differ from the Uno's on purpose, so the
 * host tests show that core reports and checks what the port says rather than an Uno's. */
#ifndef MOTORID_HAL_PORT_H
#define MOTORID_HAL_PORT_H

#define HAL_CLOCK_HZ 48000000UL
#define HAL_PWM_MAX 1000
#define HAL_SAMPLE_PERIOD_MIN_US 100u
#define HAL_SAMPLE_PERIOD_MAX_US 65535u
#define HAL_ADC_BITS 12
#define HAL_UART_CHARACTER_US 10u
#define HAL_ROM
#define hal_rom_byte(p) (*(p))

#endif
