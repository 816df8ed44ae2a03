#include "frame.h"

#include "crc16.h"

/* The per-byte path (frame_put -> stuff -> emit) runs for every byte on the wire: keep it
 * free of calls on an 8-bit CPU. */
#if defined(__GNUC__)
#define FRAME_INLINE static inline __attribute__((always_inline))
#else
#define FRAME_INLINE static inline
#endif

FRAME_INLINE void emit(frame_writer_t *w, uint8_t byte)
{
    if (w->written >= w->room) {
        w->overflow = true;
        return;
    }
    w->ring->data[w->pos++] = byte;
    w->written++;
}

FRAME_INLINE void close_block(frame_writer_t *w)
{
    if (!w->overflow) {
        w->ring->data[w->code_pos] = w->code;
    }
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

void frame_begin(frame_writer_t *w, tx_ring_t *ring)
{
    w->ring = ring;
    w->crc = 0;
    w->pos = ring->head;
    w->written = 0;
    w->room = tx_ring_free(ring);
    w->overflow = false;
    open_block(w);
}

void frame_put(frame_writer_t *w, uint8_t byte)
{
    w->crc = crc16_update(w->crc, byte);
    stuff(w, byte);
}

void frame_put_u16(frame_writer_t *w, uint16_t value)
{
    frame_put(w, (uint8_t)value);
    frame_put(w, (uint8_t)(value >> 8));
}

void frame_put_u32(frame_writer_t *w, uint32_t value)
{
    frame_put_u16(w, (uint16_t)value);
    frame_put_u16(w, (uint16_t)(value >> 16));
}

bool frame_end(frame_writer_t *w)
{
    uint16_t crc = w->crc;
    stuff(w, (uint8_t)crc);
    stuff(w, (uint8_t)(crc >> 8));
    close_block(w);
    emit(w, 0x00);
    if (w->overflow) {
        return false;
    }
    w->ring->head = w->pos; /* one byte store: the UART sees the whole frame at once */
    return true;
}

void frame_reader_init(frame_reader_t *r)
{
    r->len = 0;
    r->overflow = false;
    r->done = false;
}

/* Decode r->buf[0 .. r->len) in place; return the decoded length or -1. */
static int16_t cobs_decode_in_place(frame_reader_t *r)
{
    uint8_t in = 0;
    uint8_t out = 0;
    while (in < r->len) {
        uint8_t code = r->buf[in++];
        if (code == 0) {
            return -1;
        }
        for (uint8_t i = 1; i < code; i++) {
            if (in >= r->len) {
                return -1;
            }
            r->buf[out++] = r->buf[in++];
        }
        if (code != 0xFF && in < r->len) {
            r->buf[out++] = 0;
        }
    }
    return out;
}

frame_status_t frame_read_byte(frame_reader_t *r, uint8_t byte)
{
    if (r->done) {
        r->done = false;
        r->len = 0;
    }
    if (byte != 0) {
        if (r->len < RX_FRAME_MAX) {
            r->buf[r->len++] = byte;
        } else {
            r->overflow = true;
        }
        return FRAME_PENDING;
    }
    /* delimiter: judge what was collected, then start over */
    bool overflow = r->overflow;
    uint8_t encoded = r->len;
    r->overflow = false;
    if (overflow) {
        r->len = 0;
        return FRAME_TOO_LONG;
    }
    if (encoded == 0) {
        return FRAME_EMPTY;
    }
    int16_t n = cobs_decode_in_place(r);
    if (n < 0) {
        r->len = 0;
        return FRAME_BAD_COBS;
    }
    if (n < 3) {
        r->len = 0;
        return FRAME_TOO_SHORT;
    }
    uint8_t payload = (uint8_t)(n - 2);
    uint16_t sent = (uint16_t)(r->buf[payload] | (r->buf[payload + 1] << 8));
    r->len = payload;
    r->done = true;
    if (crc16_xmodem(r->buf, payload) != sent) {
        return FRAME_BAD_CRC;
    }
    return FRAME_OK;
}
