/* motorid firmware for an Arduino Uno: protocol v1 device on UART0 (docs/protocol.md). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "../core/device.h"
#include "../core/protocol.h"
#include "hal_avr.h"

/* MCUSR survives here from the reset vector; the watchdog is off until main() enables it. */
static uint8_t reset_flags __attribute__((section(".noinit")));

void read_reset_flags(void) __attribute__((naked, used, section(".init3")));
void read_reset_flags(void)
{
    reset_flags = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

int main(void)
{
    hal_init();
    dev_init((reset_flags & _BV(WDRF)) ? FAULT_WATCHDOG_RESET : FAULT_NONE);
    wdt_enable(WDTO_250MS); /* a hung loop resets the device; power-on output is zero */
    sei();
    for (;;) {
        wdt_reset();
        int16_t byte;
        while ((byte = hal_rx_byte()) >= 0) {
            dev_rx_byte((uint8_t)byte);
        }
        dev_poll();
        cli();
        if (hal_rx_empty() && dev_idle()) {
            sleep_enable();
            sei(); /* the instruction after sei runs first: no interrupt is missed */
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
