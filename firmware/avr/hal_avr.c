/* core/hal.h for the ATmega328P at 16 MHz; its constants are in hal_port.h. */
#include "hal_avr.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>

#include "../core/hal.h"

#ifndef BAUD
#define BAUD 1000000UL
#endif
#ifndef PWM_PRESCALER
#define PWM_PRESCALER 1 /* 1: 62.5 kHz (TB6612FNG); 8: 7.8 kHz (L298N) */
#endif

#if PWM_PRESCALER == 1
#define PWM_CS _BV(CS00)
#elif PWM_PRESCALER == 8
#define PWM_CS _BV(CS01)
#elif PWM_PRESCALER == 64
#define PWM_CS (_BV(CS01) | _BV(CS00))
#else
#error "PWM_PRESCALER must be 1, 8 or 64"
#endif

/* double-speed UART: UBRR = F_CPU / (8 BAUD) - 1, rounded (1 Mbaud: 1; 115200: 16) */
#define UBRR_VALUE ((F_CPU + 4UL * BAUD) / (8UL * BAUD) - 1UL)

#if HAL_ADC_PRESCALER == 128
#define ADC_PS (_BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0))
#else
#error "HAL_ADC_PRESCALER: only 128 is set up here"
#endif

#define PWM_BIT _BV(PD6)
#define DIR1_BIT _BV(PD7)
#define DIR2_BIT _BV(PB0)
#define ENC_MASK (_BV(PD2) | _BV(PD3))

#define RX_RING_SIZE 64u

/* Written by an interrupt and read by the main loop, or the other way round: volatile. The
 * 16-bit ones are read with interrupts disabled. (uno-sim reads the two counters by name.) */
/* the encoder position; avr/tick.S reads it by name */
volatile int16_t port_encoder_count;
static uint8_t encoder_state; /* encoder interrupts only */
static volatile uint16_t quadrature_errors;
static volatile uint8_t rx_buf[RX_RING_SIZE];
static volatile uint8_t rx_head; /* written by the receive interrupt */
static volatile uint8_t rx_tail; /* written by the main loop */
static volatile uint16_t rx_overflows;

/* x4 quadrature: index (previous << 2 | current), state = A | B << 1. ILLEGAL marks a change
 * of both channels at once: a step was missed and its direction is unknown, so the count
 * stays and hal_quadrature_errors() counts it. */
#define ILLEGAL 2
static const int8_t quadrature_step[16] PROGMEM = {
    0, +1, -1, ILLEGAL,
    -1, 0, ILLEGAL, +1,
    +1, ILLEGAL, 0, -1,
    ILLEGAL, -1, +1, 0,
};

void hal_init(void)
{
    /* output zero before anything else: PWM pin and direction pins low */
    PORTD &= (uint8_t)~(PWM_BIT | DIR1_BIT);
    PORTB &= (uint8_t)~DIR2_BIT;
    DDRD |= PWM_BIT | DIR1_BIT;
    DDRB |= DIR2_BIT;

    /* Timer0 fast PWM (mode 3, TOP 0xFF); OC0A connected only while 0 < |duty| < 256 */
    TCCR0A = _BV(WGM01) | _BV(WGM00);
    TCCR0B = PWM_CS;
    OCR0A = 0;

    /* encoder: inputs with pull-ups, INT0/INT1 on any change */
    DDRD &= (uint8_t)~ENC_MASK;
    PORTD |= ENC_MASK;
    encoder_state = (uint8_t)((PIND & ENC_MASK) >> PD2);
    EICRA = _BV(ISC00) | _BV(ISC10);
    EIFR = _BV(INTF0) | _BV(INTF1);
    EIMSK = _BV(INT0) | _BV(INT1);

    /* UART0: U2X before UBRR, 8N1, receive interrupt; transmit interrupt on demand */
    UCSR0A = _BV(U2X0);
    UBRR0H = (uint8_t)(UBRR_VALUE >> 8);
    UBRR0L = (uint8_t)UBRR_VALUE;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    /* ADC: AVcc reference, channel 0 (A0), right-adjusted, digital input off on A0. The first
     * conversion after enabling takes 25 ADC clocks (200 us): get it over with here, so that
     * every conversion a sample tick starts takes 13 (104 us). */
    ADMUX = _BV(REFS0);
    DIDR0 = _BV(ADC0D);
    ADCSRA = _BV(ADEN) | ADC_PS;
    ADCSRA = _BV(ADEN) | _BV(ADSC) | ADC_PS;
    while (ADCSRA & _BV(ADSC)) {
    }

    set_sleep_mode(SLEEP_MODE_IDLE);
}

/* The pins for a signed duty: the sample interrupt's and hal_pwm_set()'s. */
static inline __attribute__((always_inline)) void pwm_apply(int16_t duty)
{
    uint16_t magnitude = (uint16_t)(duty < 0 ? -duty : duty);
    if (duty > 0) {
        PORTB &= (uint8_t)~DIR2_BIT;
        PORTD |= DIR1_BIT;
    } else if (duty < 0) {
        PORTD &= (uint8_t)~DIR1_BIT;
        PORTB |= DIR2_BIT;
    } else {
        PORTD &= (uint8_t)~DIR1_BIT;
        PORTB &= (uint8_t)~DIR2_BIT;
    }
    if (magnitude == 0) {
        TCCR0A = _BV(WGM01) | _BV(WGM00);
        PORTD &= (uint8_t)~PWM_BIT;
    } else if (magnitude >= HAL_PWM_MAX) {
        TCCR0A = _BV(WGM01) | _BV(WGM00);
        PORTD |= PWM_BIT;
    } else {
        /* fast PWM, non-inverting: high for OCR0A + 1 of 256 timer counts */
        OCR0A = (uint8_t)(magnitude - 1u);
        TCCR0A = _BV(COM0A1) | _BV(WGM01) | _BV(WGM00);
    }
}

uint16_t hal_current_read(void)
{
    while (ADCSRA & _BV(ADSC)) { /* only after a STOP less than a conversion after a tick */
    }
    return ADC;
}

void hal_pwm_set(int16_t duty)
{
    pwm_apply(duty);
}

int16_t hal_encoder_count(void)
{
    uint8_t s = hal_irq_save();
    int16_t count = port_encoder_count;
    hal_irq_restore(s);
    return count;
}

void hal_sample_timer_start(uint16_t period_us)
{
    /* Timer1 CTC (mode 4), prescaler 8: HAL_TIMER1_COUNTS_PER_US (2 at 16 MHz) */
    TCCR1B = 0;
    TCCR1A = 0;
    TCNT1 = 0;
    OCR1A = (uint16_t)(HAL_TIMER1_COUNTS_PER_US * period_us - 1u);
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = _BV(WGM12) | _BV(CS11);
}

uint16_t hal_sample_timer_elapsed_us(void)
{
    uint32_t counts = TCNT1;
    if (TIFR1 & _BV(OCF1A)) { /* a tick is pending: count its whole period too */
        counts = (uint32_t)TCNT1 + OCR1A + 1u;
    }
    return (uint16_t)(counts / HAL_TIMER1_COUNTS_PER_US);
}

void hal_tx_kick(void)
{
    uint8_t s = hal_irq_save();
    UCSR0B |= _BV(UDRIE0);
    hal_irq_restore(s);
}

void hal_tx_wait(void)
{
    /* The UART interrupt drains the ring: a full ring empties in 24 ms even at 115,200 baud.
     * The watchdog is deliberately not fed here, so a UART that stopped sending resets the
     * device (FAULT WATCHDOG_RESET at the next HELLO) instead of hanging it. */
}

uint8_t hal_irq_save(void)
{
    uint8_t sreg = SREG;
    cli();
    return sreg;
}

void hal_irq_restore(uint8_t state)
{
    __asm__ __volatile__("" ::: "memory"); /* core's writes land before interrupts return */
    SREG = state;
}

uint16_t hal_rx_overflows(void)
{
    uint8_t s = hal_irq_save();
    uint16_t n = rx_overflows;
    hal_irq_restore(s);
    return n;
}

uint16_t hal_quadrature_errors(void)
{
    uint8_t s = hal_irq_save();
    uint16_t n = quadrature_errors;
    hal_irq_restore(s);
    return n;
}

int16_t hal_rx_byte(void)
{
    uint8_t tail = rx_tail;
    if (tail == rx_head) {
        return -1;
    }
    uint8_t byte = rx_buf[tail];
    rx_tail = (uint8_t)((tail + 1u) & (RX_RING_SIZE - 1u));
    return byte;
}

bool hal_rx_empty(void)
{
    return rx_tail == rx_head;
}

#ifndef HAL_TICK /* the Uno's is avr/tick.S: the same, in assembly */
ISR(TIMER1_COMPA_vect)
{
    /* The conversion the last tick started has ended (it takes 104 us). The next one starts
     * now: its sample-and-hold closes 1.5 ADC clocks (12 us) after ADSC is set, so the
     * current of row k is i(t_k + the interrupt's entry + 12 us), firmware/README.md. */
    uint16_t current = ADC;
    ADCSRA = _BV(ADEN) | _BV(ADSC) | ADC_PS;
    int16_t count = port_encoder_count;
    sei(); /* the UART's three characters last 30 us at 1 Mbaud: let its interrupt in */
    int16_t duty = dev_tick(count, current);
    if (duty != DEV_DUTY_UNCHANGED) {
        pwm_apply(duty);
    }
}
#endif

ISR(INT0_vect)
{
    uint8_t state = (uint8_t)(PIND & ENC_MASK);
    state >>= PD2; /* shifted as a byte: the int shift costs the interrupt 3 cycles more */
    int8_t step = (int8_t)pgm_read_byte(&quadrature_step[(uint8_t)(encoder_state << 2) | state]);
    encoder_state = state;
    if (__builtin_expect(step == ILLEGAL, 0)) {
        quadrature_errors++;
    } else {
        port_encoder_count += step;
    }
}

ISR(INT1_vect, ISR_ALIASOF(INT0_vect));

ISR(USART_RX_vect)
{
    uint8_t status = UCSR0A; /* before UDR0: DOR0 belongs to the character read next */
    uint8_t byte = UDR0;
    if (status & _BV(DOR0)) {
        rx_overflows++; /* the UART itself lost a character: its three were not read in time */
    }
    uint8_t head = rx_head;
    uint8_t next = (uint8_t)((head + 1u) & (RX_RING_SIZE - 1u));
    if (next == rx_tail) {
        rx_overflows++; /* the frame then fails its CRC and is answered with NACK */
        return;
    }
    rx_buf[head] = byte;
    rx_head = next;
}

#ifndef HAL_TX_INTERRUPT /* the Uno's is avr/frame_put.S: the same, in assembly */
ISR(USART_UDRE_vect)
{
    int16_t byte = dev_tx_pop();
    if (byte >= 0) {
        UDR0 = (uint8_t)byte;
    } else {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
    }
}
#endif
