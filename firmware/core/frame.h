/* Serial framing of docs/protocol.md: COBS(payload || crc16_le(payload, init)) || 0x00, the
 * CRC's initial value given by the protocol version (core/crc16.h).
 *
 * The transmit side encodes straight into the UART's transmit ring (no frame buffer) and
 * commits the frame only if all of it fitted. The receive side decodes COBS byte by byte as
 * the bytes arrive and checks the CRC at the delimiter. It keeps up to FRAME_RX_BUFFER
 * decoded bytes; a frame type that may be longer (SETPOINTS) keeps only its header and hands
 * the rest to its user byte by byte (frame_stream_header(), frame_stream_byte()), so long
 * host frames need no frame-sized buffer.
 */
#ifndef MOTORID_FRAME_H
#define MOTORID_FRAME_H

#include <stdbool.h>
#include <stdint.h>

#define TX_RING_SIZE 256u   /* u8 indices wrap by themselves */
#define FRAME_RX_BUFFER 38u /* payload bytes kept: the longest buffered host frame is RUN's */
#define FRAME_DECODED_MAX 252u /* payload (<= 250) and CRC */

/* Bytes waiting for the UART: the main loop writes at head, the UART interrupt reads at tail.
 * The bytes are volatile too, so they are stored before head moves past them. */
typedef struct tx_ring {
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

/* One frame being encoded into a ring; nothing is visible to the UART before frame_end().
 * The caller makes sure first that the ring has FRAME_ENCODED_MAX(payload) bytes free. */
typedef struct {
    tx_ring_t *ring;
    uint16_t crc;
    uint8_t pos;      /* ring index of the next encoded byte */
    uint8_t code_pos; /* ring index of the open COBS block's code byte */
    uint8_t code;     /* 1 + data bytes in the open block */
} frame_writer_t;

/* Largest encoded frame, delimiter included, for a payload of n bytes (n <= 250). */
#define FRAME_ENCODED_MAX(n) ((n) + 2u + 2u + 1u)

void frame_begin(frame_writer_t *w, tx_ring_t *ring, uint16_t crc_init);
void frame_put(frame_writer_t *w, uint8_t byte);
/* n bytes from data (a body kept in its wire layout, core/protocol.h). A port may have its own
 * (its hal_port.h defines HAL_FRAME_PUT_BYTES): the Uno's is avr/frame_put.S, which reads the
 * writer at the offsets checked in core/frame.c. */
void frame_put_bytes(frame_writer_t *w, const void *data, uint8_t n);
/* Append CRC and delimiter and commit the frame. */
void frame_end(frame_writer_t *w);

/* Result of feeding one received byte. */
typedef enum {
    FRAME_PENDING = 0,  /* no complete frame yet */
    FRAME_OK = 1,       /* payload of reader->len bytes, the first up to FRAME_RX_BUFFER of
                           them in reader->buf (a streamed frame: its header) */
    FRAME_EMPTY = 2,    /* a lone delimiter (host resynchronising): ignore */
    FRAME_BAD_COBS = -1,
    FRAME_TOO_SHORT = -2,
    FRAME_TOO_LONG = -3,   /* longer than 252 decoded bytes (len 0), or a valid frame
                              longer than FRAME_RX_BUFFER that is not streamed (len set, its
                              first FRAME_RX_BUFFER bytes in buf) */
    FRAME_BAD_CRC = -4
} frame_status_t;

typedef struct {
    uint8_t buf[FRAME_RX_BUFFER];
    uint8_t count;       /* decoded bytes so far (CRC included) */
    uint8_t keep;        /* decoded bytes kept in buf; the rest is streamed */
    uint8_t block_left;  /* COBS data bytes left in the open block; 0: a code byte is next */
    bool zero_due;       /* the open block ends with an implied zero, sent if another follows */
    bool overflow;       /* the frame is longer than it may be */
    uint8_t lag[2];      /* the last two decoded bytes: the CRC once the delimiter comes */
    uint16_t crc;        /* CRC of the decoded bytes before those two */
    uint16_t crc_init;
    uint8_t len;         /* after FRAME_OK, FRAME_BAD_CRC or a valid FRAME_TOO_LONG: the
                            payload length */
} frame_reader_t;

void frame_reader_init(frame_reader_t *r, uint16_t crc_init);
frame_status_t frame_read_byte(frame_reader_t *r, uint8_t byte);

/* Implemented by the reader's user (core/device.c for the device). For a frame whose first
 * decoded byte is `type`: how many decoded bytes to keep in the buffer before the rest is
 * handed to frame_stream_byte(), or 0 to keep the whole frame (at most FRAME_RX_BUFFER
 * bytes, else FRAME_TOO_LONG once its CRC is found valid). */
uint8_t frame_stream_header(uint8_t type);

/* Decoded byte `index` (>= the header) of a streamed frame, before its CRC is known: the last
 * two bytes streamed are the CRC itself. Whatever the user does with them must be undone or
 * ignored unless the frame then comes out FRAME_OK. */
void frame_stream_byte(uint8_t index, uint8_t byte);

#endif
