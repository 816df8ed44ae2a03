#include "fake_hal.h"

#include <string.h>

#include "../core/device.h"
#include "../core/hal.h"

int16_t fake_pwm = 0x7FFF; /* anything but 0: dev_init() must zero it */
int16_t fake_encoder;
uint16_t fake_timer_period_us;
uint16_t fake_elapsed_us;
uint8_t fake_wire[FAKE_WIRE_MAX];
size_t fake_wire_len;
unsigned fake_tx_waits;
bool fake_uart_stalled;
static uint32_t stalled_us; /* time waited on the stalled UART since its last tick */
uint16_t fake_rx_overflows;
uint16_t fake_quadrature_errors;
uint16_t fake_current;
unsigned fake_adc_starts;
unsigned fake_adc_reads;
static uint16_t adc_held; /* what the last conversion sampled */

void hal_pwm_set(int16_t duty) { fake_pwm = duty; }
int16_t hal_encoder_count(void) { return fake_encoder; }
void hal_sample_timer_start(uint16_t period_us)
{
    fake_timer_period_us = period_us;
    fake_elapsed_us = 0;
}
uint16_t hal_sample_timer_elapsed_us(void) { return fake_elapsed_us; }
void hal_tx_kick(void) {}
void hal_tx_wait(void)
{
    fake_tx_waits++;
    if (!fake_uart_stalled) {
        fake_uart_drain();
        return;
    }
    /* nothing goes out, and a character's time passes: the sample timer fires meanwhile */
    stalled_us += HAL_UART_CHARACTER_US;
    if (fake_timer_period_us != 0 && stalled_us >= fake_timer_period_us) {
        stalled_us = 0;
        fake_tick();
    }
}
uint8_t hal_irq_save(void) { return 0; }
void hal_irq_restore(uint8_t state) { (void)state; }
uint16_t hal_rx_overflows(void) { return fake_rx_overflows; }
uint16_t hal_quadrature_errors(void) { return fake_quadrature_errors; }
uint16_t hal_current_read(void)
{
    fake_adc_reads++;
    return adc_held;
}

void fake_uart_drain(void)
{
    int16_t byte;
    while ((byte = dev_tx_pop()) >= 0) {
        if (fake_wire_len < FAKE_WIRE_MAX) {
            fake_wire[fake_wire_len++] = (uint8_t)byte;
        }
    }
}

void fake_tick(void)
{
    fake_elapsed_us = 0;
    /* as a port does: the last conversion's result, this tick's conversion (its
     * sample-and-hold closes at the start), then the duty */
    uint16_t current = adc_held;
    adc_held = fake_current;
    fake_adc_starts++;
    int16_t duty = dev_tick(fake_encoder, current);
    if (duty != DEV_DUTY_UNCHANGED) {
        hal_pwm_set(duty);
    }
}

void fake_reset(void)
{
    fake_wire_len = 0;
    fake_tx_waits = 0;
    fake_uart_stalled = false;
    stalled_us = 0;
    fake_encoder = 0;
    fake_rx_overflows = 0;
    fake_quadrature_errors = 0;
    fake_current = 0;
    fake_adc_starts = 0;
    fake_adc_reads = 0;
    adc_held = 0xFFFF; /* no conversion yet */
}
