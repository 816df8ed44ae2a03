/* Serial framing of docs/protocol.md: COBS(payload || crc16_le(payload)) || 0x00.
 *
 * The transmit side encodes straight into the UART's transmit ring (no frame buffer) and
 * commits the frame only if all of it fitted; the receive side collects bytes up to the
 * 0x00 delimiter and decodes them in place.
 */
#ifndef MOTORID_FRAME_H
#define MOTORID_FRAME_H

#include <stdbool.h>
#include <stdint.h>

#define TX_RING_SIZE 256u /* u8 indices wrap by themselves */
#define RX_FRAME_MAX 40u  /* encoded bytes; the longest host frame (RUN) is 34 with its 0x00 */

/* Bytes waiting for the UART: the main loop writes at head, the UART interrupt reads at tail.
 * The bytes are volatile too, so they are stored before head moves past them. */
typedef struct {
    volatile uint8_t data[TX_RING_SIZE];
    volatile uint8_t head;
    volatile uint8_t tail;
} tx_ring_t;

static inline uint8_t tx_ring_used(const tx_ring_t *ring)
{
    return (uint8_t)(ring->head - ring->tail);
}

static inline uint8_t tx_ring_free(const tx_ring_t *ring)
{
    return (uint8_t)(TX_RING_SIZE - 1u - tx_ring_used(ring));
}

/* One frame being encoded into a ring; nothing is visible to the UART before frame_end(). */
typedef struct {
    tx_ring_t *ring;
    uint16_t crc;
    uint8_t pos;      /* ring index of the next encoded byte */
    uint8_t code_pos; /* ring index of the open COBS block's code byte */
    uint8_t code;     /* 1 + data bytes in the open block */
    uint8_t written;  /* encoded bytes so far */
    uint8_t room;     /* free bytes in the ring when the frame began */
    bool overflow;
} frame_writer_t;

/* Largest encoded frame, delimiter included, for a payload of n bytes (n <= 250). */
#define FRAME_ENCODED_MAX(n) ((n) + 2u + 2u + 1u)

void frame_begin(frame_writer_t *w, tx_ring_t *ring);
void frame_put(frame_writer_t *w, uint8_t byte);
void frame_put_u16(frame_writer_t *w, uint16_t value);
void frame_put_u32(frame_writer_t *w, uint32_t value);
/* Append CRC and delimiter; commit and return true, or drop the frame if the ring was full. */
bool frame_end(frame_writer_t *w);

/* Result of feeding one received byte. */
typedef enum {
    FRAME_PENDING = 0,  /* no complete frame yet */
    FRAME_OK = 1,       /* payload in reader->buf[0 .. reader->len) */
    FRAME_EMPTY = 2,    /* a lone delimiter (host resynchronising): ignore */
    FRAME_BAD_COBS = -1,
    FRAME_TOO_SHORT = -2,
    FRAME_TOO_LONG = -3,
    FRAME_BAD_CRC = -4
} frame_status_t;

typedef struct {
    uint8_t buf[RX_FRAME_MAX];
    uint8_t len;
    bool overflow;
    bool done; /* buf holds the last frame's payload; the next byte starts a new frame */
} frame_reader_t;

void frame_reader_init(frame_reader_t *r);
frame_status_t frame_read_byte(frame_reader_t *r, uint8_t byte);

#endif
