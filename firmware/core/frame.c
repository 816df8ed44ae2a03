#include "frame.h"

#include <stddef.h>

#include "crc16.h"
#include "hal.h"

/* The per-byte path (frame_put -> stuff -> emit) runs for every byte on the wire: keep it
 * free of calls on an 8-bit CPU. */
#if defined(__GNUC__)
#define FRAME_INLINE static inline __attribute__((always_inline))
#else
#define FRAME_INLINE static inline
#endif

FRAME_INLINE void emit(frame_writer_t *w, uint8_t byte)
{
    w->ring->data[w->pos++] = byte;
}

FRAME_INLINE void close_block(frame_writer_t *w)
{
    w->ring->data[w->code_pos] = w->code;
}

FRAME_INLINE void open_block(frame_writer_t *w)
{
    w->code_pos = w->pos;
    w->code = 1;
    emit(w, 0xFF); /* placeholder, patched by close_block() */
}

FRAME_INLINE void stuff(frame_writer_t *w, uint8_t byte)
{
    if (w->code == 0xFF) { /* 254 data bytes: the block ends without an implied zero */
        close_block(w);
        open_block(w);
    }
    if (byte == 0) {
        close_block(w);
        open_block(w);
    } else {
        emit(w, byte);
        w->code++;
    }
}

void frame_begin(frame_writer_t *w, tx_ring_t *ring, uint16_t crc_init)
{
    w->ring = ring;
    w->crc = crc_init;
    w->pos = ring->head;
    open_block(w);
}

#ifdef HAL_FRAME_PUT_BYTES
/* the port's frame_put_bytes() does every byte */
void frame_put(frame_writer_t *w, uint8_t byte)
{
    frame_put_bytes(w, &byte, 1);
}
#else
void frame_put(frame_writer_t *w, uint8_t byte)
{
    w->crc = crc16_update(w->crc, byte);
    stuff(w, byte);
}
#endif

#ifndef HAL_FRAME_PUT_BYTES
void frame_put_bytes(frame_writer_t *w, const void *data, uint8_t n)
{
    const uint8_t *p = data;
    while (n--) {
        frame_put(w, *p++);
    }
}
#endif

#if defined(__AVR__)
/* avr/frame_put.S reads the writer and the ring at these offsets */
#define AT(type, field, offset) \
    typedef char at_##type##_##field[offsetof(type, field) == (offset) ? 1 : -1]
AT(frame_writer_t, ring, 0);
AT(frame_writer_t, crc, 2);
AT(frame_writer_t, pos, 4);
AT(frame_writer_t, code_pos, 5);
AT(frame_writer_t, code, 6);
AT(tx_ring_t, head, 256);
AT(tx_ring_t, tail, 257);
#endif

void frame_end(frame_writer_t *w)
{
    uint16_t crc = w->crc;
    frame_put(w, (uint8_t)crc); /* the CRC's own bytes change w->crc, which is not used again */
    frame_put(w, (uint8_t)(crc >> 8));
    close_block(w);
    emit(w, 0x00);
    w->ring->head = w->pos; /* one byte store: the UART sees the whole frame at once */
}

static void start_frame(frame_reader_t *r)
{
    r->count = 0;
    r->keep = FRAME_RX_BUFFER;
    r->block_left = 0;
    r->zero_due = false;
    r->overflow = false;
    r->crc = r->crc_init;
}

void frame_reader_init(frame_reader_t *r, uint16_t crc_init)
{
    r->crc_init = crc_init;
    r->len = 0;
    start_frame(r);
}

/* One decoded byte: the CRC runs two bytes behind (the last two are the CRC itself). */
static __attribute__((noinline)) void decoded(frame_reader_t *r, uint8_t byte)
{
    uint8_t i = r->count;
    if (i >= FRAME_DECODED_MAX) {
        r->overflow = true;
        return;
    }
    if (i == 0) {
        uint8_t header = frame_stream_header(byte);
        if (header != 0) {
            r->keep = header;
        }
    }
    if (i < r->keep) {
        r->buf[i] = byte;
    } else if (r->keep < FRAME_RX_BUFFER) {
        frame_stream_byte(i, byte);
    }
    if (i >= 2) {
        r->crc = crc16_update(r->crc, r->lag[0]);
    }
    r->lag[0] = r->lag[1];
    r->lag[1] = byte;
    r->count = (uint8_t)(i + 1u);
}

frame_status_t frame_read_byte(frame_reader_t *r, uint8_t byte)
{
    if (byte != 0) {
        if (r->overflow) {
            return FRAME_PENDING; /* discard up to the delimiter */
        }
        uint8_t left = r->block_left;
        if (left == 0) { /* a code byte: the previous block's implied zero is due */
            bool zero = r->zero_due;
            r->block_left = (uint8_t)(byte - 1u);
            r->zero_due = byte != 0xFF;
            if (!zero) {
                return FRAME_PENDING;
            }
            byte = 0;
        } else {
            r->block_left = (uint8_t)(left - 1u);
        }
        decoded(r, byte);
        return FRAME_PENDING;
    }
    /* delimiter: judge what was collected, then start over */
    frame_status_t status;
    uint8_t n = r->count;
    if (r->overflow) {
        r->len = 0;
        status = FRAME_TOO_LONG;
    } else if (r->block_left != 0) {
        status = FRAME_BAD_COBS; /* the last block is cut short */
    } else if (n == 0) {
        status = r->zero_due ? FRAME_TOO_SHORT : FRAME_EMPTY; /* 0x01 0x00 decodes to nothing */
    } else if (n < 3) {
        status = FRAME_TOO_SHORT;
    } else {
        uint8_t len = (uint8_t)(n - 2u);
        r->len = len;
        if (r->crc != (uint16_t)(r->lag[0] | (r->lag[1] << 8))) {
            status = FRAME_BAD_CRC;
        } else if (len > r->keep && r->keep == FRAME_RX_BUFFER) {
            status = FRAME_TOO_LONG; /* a valid frame longer than a buffered one may be */
        } else {
            status = FRAME_OK;
        }
    }
    start_frame(r);
    return status;
}
