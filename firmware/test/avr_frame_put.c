/* make test-avr: the Uno's per-byte framing (avr/frame_put.S's frame_put_bytes()) against
 * core/frame.c's C (built a second time for the AVR as frame_*_c), on a simulated ATmega328P
 * (simavr). Random frames, 0 to 250 payload bytes (all zeros, none, a mix, runs of zeros),
 * put in random pieces (frame_put and frame_put_bytes of 0 to 40 bytes) into two rings that
 * start at the same random index, so every frame wraps somewhere: every byte of the ring,
 * its head, and the writer after every piece must be the same. The result goes out of the
 * UART ("frame_put assembly against C on the AVR: ...") and the program stops. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdio.h>
#include <string.h>

#include "../core/frame.h"

void frame_begin_c(frame_writer_t *w, tx_ring_t *ring, uint16_t crc_init);
void frame_put_c(frame_writer_t *w, uint8_t byte);
void frame_put_bytes_c(frame_writer_t *w, const void *data, uint8_t n);
void frame_end_c(frame_writer_t *w);

/* avr/frame_put.S's transmit interrupt takes from this ring; here it is the assembly's */
tx_ring_t dev_tx_ring;
static tx_ring_t ring_c;

/* core/frame.c's reader hands long frames to these; the test reads nothing */
uint8_t frame_stream_header(uint8_t type)
{
    (void)type;
    return 0;
}
void frame_stream_byte(uint8_t index, uint8_t byte)
{
    (void)index;
    (void)byte;
}

static int put(char c, FILE *f)
{
    (void)f;
    loop_until_bit_is_set(UCSR0A, UDRE0);
    UDR0 = (uint8_t)c;
    return 0;
}

static FILE out = FDEV_SETUP_STREAM(put, NULL, _FDEV_SETUP_WRITE);

static uint32_t rng_state = 2463534242u;
static uint32_t rng(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}

static bool same_writer(const frame_writer_t *a, const frame_writer_t *c)
{
    return a->crc == c->crc && a->pos == c->pos && a->code_pos == c->code_pos
           && a->code == c->code;
}

int main(void)
{
    UCSR0B = _BV(TXEN0);
    stdout = &out;
    static uint8_t payload[250];
    unsigned failed = 0;
    unsigned long bytes = 0;
    const uint16_t trials = 2000;
    for (uint16_t trial = 0; trial < trials; trial++) {
        uint8_t n = (uint8_t)(trial < 251 ? trial : rng() % 251u);
        uint8_t kind = (uint8_t)(trial % 4);
        for (uint8_t i = 0; i < n; i++) {
            uint8_t b = (uint8_t)rng();
            payload[i] = kind == 0 ? 0 : kind == 1 ? (uint8_t)(b | 1u)
                         : kind == 2 ? b : ((rng() % 3u) == 0 ? 0 : b);
        }
        uint8_t start = (uint8_t)rng();
        memset((void *)&dev_tx_ring, 0x55, sizeof dev_tx_ring);
        memset((void *)&ring_c, 0x55, sizeof ring_c);
        dev_tx_ring.head = dev_tx_ring.tail = ring_c.head = ring_c.tail = start;
        uint16_t init = (uint16_t)(trial & 1 ? 0xFFFFu : 0x0000u);
        frame_writer_t wa, wc;
        frame_begin(&wa, &dev_tx_ring, init);
        frame_begin_c(&wc, &ring_c, init);
        bool ok = true;
        for (uint8_t i = 0; i < n && ok;) {
            uint8_t piece = (uint8_t)(rng() % 41u);
            if (piece > n - i) {
                piece = (uint8_t)(n - i);
            }
            if (piece == 1 && (rng() & 1u)) {
                frame_put(&wa, payload[i]);
                frame_put_c(&wc, payload[i]);
            } else {
                frame_put_bytes(&wa, payload + i, piece);
                frame_put_bytes_c(&wc, payload + i, piece);
            }
            i = (uint8_t)(i + piece);
            ok = same_writer(&wa, &wc);
        }
        if (ok) {
            frame_end(&wa);
            frame_end_c(&wc);
            ok = dev_tx_ring.head == ring_c.head
                 && memcmp((const void *)dev_tx_ring.data, (const void *)ring_c.data,
                           TX_RING_SIZE) == 0;
        }
        bytes += n;
        if (!ok && failed++ < 5) {
            printf("trial %u: %u bytes of kind %u from %u: asm head %u crc %04x, C head %u crc "
                   "%04x\n", trial, n, kind, start, dev_tx_ring.head, wa.crc, ring_c.head, wc.crc);
        }
    }
    printf("frame_put assembly against C on the AVR: %u frames, %lu payload bytes, %u failed\n",
           trials, bytes, failed);
    cli();
    sleep_cpu();
    return 0;
}
