/* What core/ needs to know of the ATmega328P port (see core/hal.h): its clock, the PWM
 * resolution of Timer0, the sample periods Timer1 can count and the ADC's resolution. No chip
 * header here (avr/pgmspace.h only reads flash). */
#ifndef MOTORID_HAL_PORT_H
#define MOTORID_HAL_PORT_H

#include <avr/pgmspace.h> /* avr-libc's flash access: no registers */

#ifndef F_CPU
#define F_CPU 16000000UL
#endif

/* Constant tables stay in flash, read with LPM. */
#define HAL_ROM PROGMEM
#define hal_rom_byte(p) pgm_read_byte(p)

#define HAL_CLOCK_HZ F_CPU

/* Timer0 fast PWM counts 256 per period; duty 256 holds the pin high (full supply). */
#define HAL_PWM_MAX 256

/* Timer1 with prescaler 8 counts F_CPU / 8 per second: 2 counts per microsecond at 16 MHz.
 * Its 16-bit compare register then holds at most 65536 counts, 32,767 us at 16 MHz. */
#if F_CPU % 8000000UL != 0
#error "F_CPU must be a multiple of 8 MHz: Timer1 counts whole counts per microsecond"
#endif
#define HAL_TIMER1_COUNTS_PER_US (F_CPU / 8000000UL)
#define HAL_SAMPLE_PERIOD_MAX_US (0x10000UL / HAL_TIMER1_COUNTS_PER_US - 1u)

/* 5 kHz: the sample interrupt and the main loop's block packing at 16 MHz, with the link at
 * 1 Mbaud (measured in simavr, firmware/README.md section 5). */
#define HAL_SAMPLE_PERIOD_MIN_US 200u

/* A character on the link (8N1: 10 bits) in whole microseconds, rounded up: 10 at 1 Mbaud,
 * 87 at 115,200 baud. */
#ifndef BAUD
#define BAUD 1000000UL
#endif
#define HAL_UART_CHARACTER_US ((10000000UL + BAUD - 1UL) / BAUD)

/* The current channel: the 10-bit ADC on A0, its clock F_CPU / 128 (125 kHz at 16 MHz, within
 * the 50..200 kHz of full resolution). A conversion takes 13 ADC clocks (104 us), shorter than
 * the shortest sample period, so the conversion a tick starts has ended by the next tick. */
#define HAL_ADC_BITS 10
#define HAL_ADC_PRESCALER 128u
#if 13UL * HAL_ADC_PRESCALER * 1000000UL / F_CPU >= HAL_SAMPLE_PERIOD_MIN_US
#error "an ADC conversion must end within the shortest sample period"
#endif

/* The sample tick and its speed loop are this port's own, in assembly (the closed-loop tick's
 * budget at 5 kHz): dev_tick() is avr/tick.S, speed_loop_step() avr/speed_loop.S; so are the
 * per-byte paths of the link (the main loop's CPU at 5 kHz): frame_put_bytes() and the
 * transmit interrupt, avr/frame_put.S. */
#ifndef PORTABLE_TICK /* make PORTABLE_TICK=1: core's C instead, for comparison */
#define HAL_TICK 1
#define HAL_SPEED_LOOP_STEP 1
#ifndef PORTABLE_FRAMING /* make C_FRAMING=1: core/frame.c's and avr/hal_avr.c's C instead */
#define HAL_FRAME_PUT_BYTES 1
#define HAL_TX_INTERRUPT 1
#endif
#endif

#endif
