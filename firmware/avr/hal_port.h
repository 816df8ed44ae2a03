/* What core/ needs to know of the ATmega328P port (see core/hal.h): its clock, the PWM
 * resolution of Timer0 and the sample periods Timer1 can count. No chip header here. */
#ifndef MOTORID_HAL_PORT_H
#define MOTORID_HAL_PORT_H

#ifndef F_CPU
#define F_CPU 16000000UL
#endif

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

#endif
