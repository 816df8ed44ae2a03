#include "device.h"

#include <stddef.h>
#include <string.h>

#include "excitation.h"
#include "frame.h"
#include "hal.h"
#include "protocol.h"
#include "setpoints.h"
#include "speed_loop.h"
#include "tick.h"

#if DEVICE_IDLE_PERIOD_US < HAL_SAMPLE_PERIOD_MIN_US || DEVICE_IDLE_PERIOD_US > HAL_SAMPLE_PERIOD_MAX_US
#error "DEVICE_IDLE_PERIOD_US is outside the port's sample period range"
#endif

#define CAPABILITIES                                                                   \
    ((DEVICE_CURRENT_SENSE != 0 ? CAPABILITY_CURRENT : 0) | CAPABILITY_STREAM          \
     | CAPABILITY_CLOSED_LOOP | CAPABILITY_CONTINUOUS)

/* The main loop's state; the tick's is dev_tick_state (core/tick.h). */
typedef struct {
    run_body_t run;             /* the experiment's RUN, as received */
    uint32_t n_blocks;          /* blocks sent or dropped */
    uint16_t tx_dropped;
    samples_header_t block;     /* the next SAMPLES header: seq, t0 and k0 move on per block */
    uint8_t s_tail;             /* sample ring: where the next row to send is */
    uint8_t ring_rows;          /* rows the sample ring holds: 63, 41 or 31 (one stays empty) */
    bool block_deferred;        /* a whole block waits for transmit room */
    bool streaming;             /* a STREAM experiment runs: SETPOINTS are staged */
    uint32_t generated;         /* values in the setpoint ring up to this sample */
    excitation_t excitation;
    uint32_t last_rx_us;
    uint8_t latched_fault;
    uint32_t fault_time_us;
    uint32_t host_timeout_us;   /* RUN's host_timeout_ms (0: the default), in us */
    frame_reader_t rx;
    uint16_t rx_overflows_at_run;      /* the port's counters when the experiment began */
    uint16_t quadrature_errors_at_run;
    bool have_control;          /* a CONTROL since power-on; its gains are in T.loop */
    uint32_t stage_k;           /* SETPOINTS: the sample of the next staged value */
    uint32_t time_base;         /* the device clock when dev_tick_state.ticks was 0 */
    uint8_t seen_ticks;         /* the low byte of ticks at the main loop's last look */
    uint8_t stage_low;          /* its low byte */
} device_t;

static device_t dev;
tx_ring_t dev_tx_ring; /* bytes for the UART: the transmit interrupt takes them (dev_tx_pop) */
#define tx_ring dev_tx_ring

#define T dev_tick_state

/* ---- time ---------------------------------------------------------------------------- */

/* The device clock at the last tick: the tick only counts ticks, the main loop does the
 * arithmetic. Interrupts disabled. */
static __attribute__((noinline)) uint32_t tick_time(void)
{
    return dev.time_base + (uint32_t)T.ticks * T.period_us;
}

/* Count the ticks into the device clock. Interrupts disabled. */
static void fold_ticks(void)
{
    dev.time_base = tick_time();
    T.ticks = 0;
    dev.seen_ticks = 0;
}

static uint32_t now_us(void)
{
    uint8_t s = hal_irq_save();
    uint32_t t = tick_time() + hal_sample_timer_elapsed_us();
    hal_irq_restore(s);
    return t;
}

/* Restart the tick at a new period without losing device time. Interrupts disabled. */
static void retime(uint16_t period_us)
{
    dev.time_base = tick_time() + hal_sample_timer_elapsed_us();
    T.ticks = 0;
    dev.seen_ticks = 0;
    T.period_us = period_us;
    hal_sample_timer_start(period_us);
}

/* ---- replies (always delivered: wait for room) --------------------------------------- */

static void reply_begin(frame_writer_t *w, uint8_t payload_len, uint8_t type)
{
    while (tx_ring_free(&tx_ring) < FRAME_ENCODED_MAX(payload_len)) {
        hal_tx_kick();
        hal_tx_wait();
    }
    frame_begin(w, &tx_ring, PROTOCOL_CRC_INIT);
    frame_put(w, type);
}

static void reply_end(frame_writer_t *w)
{
    frame_end(w); /* room was reserved by reply_begin() */
    hal_tx_kick();
}

/* A reply of type and a body of n bytes at body. */
static void reply(uint8_t type, const void *body, uint8_t n)
{
    frame_writer_t w;
    reply_begin(&w, (uint8_t)(1u + n), type);
    frame_put_bytes(&w, body, n);
    reply_end(&w);
}

static void send_ack(uint8_t type)
{
    reply(MSG_ACK, &type, 1);
}

static void send_nack(uint8_t type, uint8_t error)
{
    uint8_t body[2] = {type, error};
    reply(MSG_NACK, body, 2);
}

static void send_fault(uint8_t code, uint32_t time_us)
{
    struct WIRE {
        uint8_t code;
        uint32_t time_us;
    } body = {code, time_us};
    reply(MSG_FAULT, &body, BODY_FAULT);
}

/* INFO's body: constants but for last_fault (INFO_LAST_FAULT). */
#define LE16(x) (uint8_t)((x) & 0xFFu), (uint8_t)(((x) >> 8) & 0xFFu)
#define LE32(x) LE16((uint32_t)(x) & 0xFFFFu), LE16(((uint32_t)(x) >> 16) & 0xFFFFu)
#define INFO_LAST_FAULT 23u
static const uint8_t info_body[BODY_INFO] HAL_ROM = {
    ANNOUNCE_VERSION, FW_VERSION_MAJOR, FW_VERSION_MINOR, FW_VERSION_PATCH,
    LE32(HAL_CLOCK_HZ), LE32(HAL_SAMPLE_PERIOD_MIN_US), LE32(HAL_SAMPLE_PERIOD_MAX_US),
    LE16(DEVICE_ENCODER_CPR), LE16(HAL_PWM_MAX), LE16(DEVICE_SUPPLY_MV), MAX_BLOCK,
    0, /* last_fault */
    /* v2 */
    CAPABILITIES, LE16(SETPOINT_RING_SIZE),
#if DEVICE_CURRENT_SENSE != 0
    LE16(DEVICE_CURRENT_REF_MV), HAL_ADC_BITS, LE16(DEVICE_CURRENT_MV_PER_A),
    LE16((uint16_t)(DEVICE_CURRENT_ZERO_MV)), DEVICE_CURRENT_SENSE,
#else
    0, 0, 0, 0, 0, 0, 0, 0, /* no current channel: its calibration is 0 */
#endif
};

static void send_info(void)
{
    frame_writer_t w;
    reply_begin(&w, 1 + BODY_INFO, MSG_INFO);
    for (uint8_t i = 0; i < BODY_INFO; i++) {
        frame_put(&w, i == INFO_LAST_FAULT ? dev.latched_fault : hal_rom_byte(&info_body[i]));
    }
    reply_end(&w);
}

static void send_heartbeat(void)
{
    struct WIRE {
        uint32_t time_us;
        uint8_t state;
        uint16_t stream_level;
        uint16_t underruns;
    } body;
    body.state = STATE_IDLE;
    body.stream_level = 0;
    body.underruns = 0;
    if (T.phase != PHASE_IDLE) {
        body.state = STATE_RUNNING;
        if (dev.streaming) {
            body.stream_level = setpoint_level(&dev_setpoints);
        }
        uint8_t s = hal_irq_save();
        body.underruns = T.underruns;
        hal_irq_restore(s);
    } else if (dev.latched_fault != FAULT_NONE) {
        body.state = STATE_FAULT;
    }
    body.time_us = now_us();
    reply(MSG_HEARTBEAT, &body, BODY_DEVICE_HEARTBEAT);
}

static void latch_fault(uint8_t code, uint32_t time_us)
{
    dev.latched_fault = code;
    dev.fault_time_us = time_us;
}

/* ---- sample blocks ------------------------------------------------------------------- */

/* Transmit room kept free of SAMPLES for the small replies (HEARTBEAT, ACK, NACK: 12 bytes at
 * most), so that answering the host never waits for a block to go out, while received bytes
 * pile up in the port's receive ring. A block needs this much room more, unless the ring is
 * empty (a block of 250 bytes must go some time). */
#define REPLY_ROOM FRAME_ENCODED_MAX(1u + BODY_DEVICE_HEARTBEAT)

static bool block_fits(uint8_t payload)
{
    uint8_t room = tx_ring_free(&tx_ring);
    return room == TX_RING_SIZE - 1u ? room >= FRAME_ENCODED_MAX(payload)
                                     : room >= FRAME_ENCODED_MAX(payload) + REPLY_ROOM;
}

/* Bytes of the sample ring from s_tail to the tick's s_head. */
/* Rows the tick has handed over (written and complete, not yet sent). */
static uint8_t rows_ready(void)
{
    uint8_t s = hal_irq_save();
    uint8_t n = (uint8_t)(dev.ring_rows - T.free_rows - T.row_pending);
    hal_irq_restore(s);
    return n;
}

/* Send (or, when the link cannot keep up, drop and count) one SAMPLES message of n rows. Each
 * row goes back to the tick as soon as its bytes are in the transmit ring; its underrun bit
 * is counted and cleared for the sample 64 later (the tick sets other samples' bits
 * meanwhile, hence one row at a time with interrupts disabled). */
static void send_block(uint8_t n)
{
    samples_header_t *h = &dev.block;
    uint8_t row = T.row_bytes;
    h->n = n;
    bool send = block_fits((uint8_t)(SAMPLES_HEADER + n * row));
    uint8_t k = (uint8_t)h->k0;
    for (uint8_t i = 0; i < n; i++, k++) {
        uint8_t mask = (uint8_t)(1u << (k & 7u));
        volatile uint8_t *bits = &dev_underrun_bits[(k >> 3) & 7u];
        uint8_t s = hal_irq_save();
        uint8_t b = *bits;
        *bits = (uint8_t)(b & ~mask);
        hal_irq_restore(s);
        h->underruns = (uint16_t)(h->underruns + ((b & mask) != 0));
    }
    frame_writer_t w;
    if (send) {
        frame_begin(&w, &tx_ring, PROTOCOL_CRC_INIT);
        frame_put(&w, MSG_SAMPLES);
        frame_put_bytes(&w, h, sizeof *h);
    } else {
        dev.tx_dropped++;
    }
    uint8_t tail = dev.s_tail;
    for (uint8_t i = 0; i < n; i++) {
        if (send) {
            frame_put_bytes(&w, (const uint8_t *)&dev_samples[tail], row);
        }
        tail = (uint8_t)(tail + row);
        if (tail == T.ring_end) {
            tail = 0;
        }
        dev.s_tail = tail;
        uint8_t s = hal_irq_save();
        T.free_rows++;
        hal_irq_restore(s);
    }
    if (send) {
        frame_end(&w);
        hal_tx_kick();
    }
    h->k0 += n;
    h->t0_us += (uint32_t)n * T.period_us;
    h->seq++;
    dev.n_blocks++;
}

/* Pack whole blocks (and the last, shorter one). While sampling, a block that does not fit
 * the transmit ring waits as long as the sample ring has room for another block; then the main
 * loop waits here for a reply ahead of it to go out, if it does a period before the tick
 * takes the sample ring's last free row (a block of 28 rows of 8 bytes fits only an empty
 * ring and leaves two rows to spare; one of 29 leaves one, too few to wait); otherwise the
 * block is dropped and counted. With drain set (sampling over) every block waits for room. */
static void pack_blocks(bool drain)
{
    dev.block_deferred = false;
    for (;;) {
        uint8_t ready = rows_ready();
        uint8_t n = dev.run.block_size;
        uint32_t left = dev.run.n_samples - dev.block.k0;
        if (drain) {
            if (ready < n) {
                n = ready;
            }
        } else if (dev.run.n_samples != 0 && left < n) {
            n = (uint8_t)left;
        }
        if (n == 0 || ready < n) {
            return;
        }
        if (!block_fits((uint8_t)(SAMPLES_HEADER + n * T.row_bytes))) {
            if (drain) {
                hal_tx_kick();
                hal_tx_wait();
                continue;
            }
            uint8_t free_rows = T.free_rows; /* one byte: read at once */
            if (free_rows > dev.run.block_size) {
                dev.block_deferred = true; /* the UART is busy with earlier blocks: later */
                return;
            }
            /* no room for another block: wait for the UART if all it must send first (until
             * the block fits beside a reply, or the ring is empty) is a reply's worth, and it
             * goes out a period before the tick takes the sample ring's last free row, so
             * that the packing has as long to give the first row back as a block sent at once
             * has (without that period, core/frame.c's C packing at 5 kHz overran) */
            uint8_t room = tx_ring_free(&tx_ring);
            uint16_t short_by = (uint16_t)(FRAME_ENCODED_MAX(SAMPLES_HEADER + n * T.row_bytes)
                                           + REPLY_ROOM - room);
            uint8_t used = (uint8_t)(TX_RING_SIZE - 1u - room);
            if (used < short_by) {
                short_by = used;
            }
            if (free_rows > 1u && short_by <= REPLY_ROOM
                && (uint32_t)short_by * HAL_UART_CHARACTER_US + hal_sample_timer_elapsed_us()
                       < (uint32_t)(free_rows - 1u) * T.period_us) {
                hal_tx_kick();
                hal_tx_wait();
                continue;
            }
        }
        send_block(n);
    }
}

/* Stop sampling now (output zero), send what was recorded, then FAULT (if any) and DONE. */
static void end_experiment(uint8_t reason, uint8_t fault, uint32_t fault_time_us)
{
    uint8_t s = hal_irq_save();
    if (T.phase == PHASE_SAMPLING) {
        T.phase = PHASE_ENDED; /* the tick leaves the sample ring alone from now on */
        hal_pwm_set(0);
    }
    hal_irq_restore(s);
    if (T.row_pending) {
        /* the last row waits for the current of the conversion its tick started (it ends
         * within a sample period; interrupts stay on meanwhile) */
        uint16_t current = hal_current_read();
        uint8_t head = T.s_head;
        dev_samples[head + ROW_CURRENT_OFFSET] = (uint8_t)current;
        dev_samples[head + ROW_CURRENT_OFFSET + 1u] = (uint8_t)(current >> 8);
        head = (uint8_t)(head + T.row_bytes);
        T.s_head = head == T.ring_end ? 0 : head;
        T.row_pending = 0;
    }
    dev.streaming = false;
    done_body_t d;
    /* the encoder matters while samples are taken; the receiver until DONE */
    d.quadrature_errors = (uint16_t)(hal_quadrature_errors() - dev.quadrature_errors_at_run);
    pack_blocks(true);
    if (fault != FAULT_NONE) {
        latch_fault(fault, fault_time_us);
        send_fault(fault, fault_time_us);
    }
    d.experiment_id = dev.run.experiment_id;
    s = hal_irq_save();
    /* every tick took a value; one that stopped sampling on its own recorded no row for it */
    d.n_samples = setpoint_next(&dev_setpoints) - T.tick_stopped;
    d.overruns = T.overruns;
    d.underruns = T.underruns;
    hal_irq_restore(s);
    d.n_blocks = dev.n_blocks;
    d.tx_dropped = dev.tx_dropped;
    d.rx_overflows = (uint16_t)(hal_rx_overflows() - dev.rx_overflows_at_run);
    d.reason = reason;
    reply(MSG_DONE, &d, BODY_DONE);
    s = hal_irq_save();
    T.phase = PHASE_IDLE;
    retime(DEVICE_IDLE_PERIOD_US);
    hal_irq_restore(s);
}

/* ---- commands ------------------------------------------------------------------------ */

/* Fields of a received body (little-endian, as the CPU: core/protocol.h) */
static uint16_t get_u16(const uint8_t *p)
{
    uint16_t v;
    memcpy(&v, p, sizeof v);
    return v;
}

static uint32_t get_u32(const uint8_t *p)
{
    uint32_t v;
    memcpy(&v, p, sizeof v);
    return v;
}

/* Keep the setpoint ring full ahead of the tick, so that the tick takes every value the same
 * way, generated or streamed: the excitation (open loop clamped to the limit) to its end
 * (n_samples 0: forever), or for STREAM zeros for the delay (the host's values come after
 * it). The ring holds SETPOINT_RING_SIZE samples, more than the sample ring's rows: the
 * sample ring overruns first if the main loop ever falls that far behind. */
static void generate(void)
{
    bool stream = T.flags & TICK_STREAM;
    uint32_t end = stream ? dev.run.excitation.delay : dev.run.n_samples;
    if (stream && end == 0) {
        return;
    }
    uint8_t s = hal_irq_save();
    uint32_t next = setpoint_next(&dev_setpoints); /* only grows: the room seen here is there */
    hal_irq_restore(s);
    uint32_t k = dev.generated;
    while (k - next < SETPOINT_RING_SIZE && (end == 0 || k != end)) {
        int16_t value = 0;
        if (!stream) {
            value = excitation_next(&dev.excitation, &dev.run.excitation);
            if (!(T.flags & TICK_CLOSED_LOOP)) {
                value = duty_clamp(value, T.limit);
            }
        }
        setpoint_stage(&dev_setpoints, k, value);
        setpoint_commit(&dev_setpoints, k);
        k++;
    }
    dev.generated = k;
}

/* 6-byte rows: every block of up to MAX_BLOCK rows fits a message; 8-byte rows: this many */
#define MAX_BLOCK_8 ((MAX_PAYLOAD - SAMPLES_HEADER) / 8u)
typedef char max_block_fits_6_byte_rows[SAMPLES_HEADER + 6u * MAX_BLOCK <= MAX_PAYLOAD ? 1 : -1];

/* The RUN in dev.run is valid: 0, or the NACK error. */
static uint8_t run_refused(void)
{
    const run_body_t *r = &dev.run;
    const excitation_params_t *e = &r->excitation;
    uint8_t channels = r->channels;
    uint8_t kind = e->kind;
    uint8_t allowed = DEVICE_CURRENT_SENSE != 0 ? CHANNEL_CURRENT : 0;
    if (r->mode == MODE_CLOSED_LOOP) {
        allowed |= CHANNEL_SETPOINT;
    }
    uint8_t block_max = channels == (CHANNEL_CURRENT | CHANNEL_SETPOINT) ? MAX_BLOCK_8 : MAX_BLOCK;
    if (r->sample_period_us - HAL_SAMPLE_PERIOD_MIN_US > HAL_SAMPLE_PERIOD_MAX_US - HAL_SAMPLE_PERIOD_MIN_US
        || (uint8_t)(r->block_size - 1u) >= block_max || r->mode > MODE_CLOSED_LOOP
        || (uint8_t)(kind - EXCITATION_STEP) > EXCITATION_STREAM - EXCITATION_STEP
        || (channels & (uint8_t)~allowed)
        || (kind == EXCITATION_PRBS && ((uint8_t)(e->order - 2u) > 14u || e->seed == 0))
        || ((uint8_t)(kind - EXCITATION_PRBS) <= EXCITATION_RAMP - EXCITATION_PRBS
            && e->clock_period == 0)
        || (kind == EXCITATION_STREAM && e->repeat != 0)) {
        return NACK_BAD_PARAMETER;
    }
    if (r->mode == MODE_CLOSED_LOOP && !dev.have_control) {
        return NACK_NO_CONTROLLER;
    }
    return 0;
}

static void command_run(const uint8_t *b)
{
    if (T.phase != PHASE_IDLE) {
        send_nack(MSG_RUN, NACK_BUSY);
        return;
    }
    memcpy(&dev.run, b, sizeof dev.run); /* nothing reads it while no experiment runs */
    uint8_t refused = run_refused();
    if (refused) {
        send_nack(MSG_RUN, refused);
        return;
    }
    const run_body_t *r = &dev.run;
    uint8_t channels = r->channels;
    uint8_t flags = 0;
    uint8_t row = 4;
    if (channels & CHANNEL_CURRENT) {
        flags |= TICK_CURRENT;
        row += 2;
    }
    if (channels & CHANNEL_SETPOINT) {
        flags |= TICK_SETPOINT;
        row += 2;
    }
    if (r->mode == MODE_CLOSED_LOOP) {
        flags |= TICK_CLOSED_LOOP;
    }
    dev.streaming = r->excitation.kind == EXCITATION_STREAM;
    if (dev.streaming) {
        flags |= TICK_STREAM;
    } else {
        excitation_start(&dev.excitation, &dev.run.excitation);
    }
    int16_t limit = (int16_t)(r->limit_duty < HAL_PWM_MAX ? r->limit_duty : HAL_PWM_MAX);
    uint16_t timeout_ms = r->host_timeout_ms;
    dev.host_timeout_us = (uint32_t)(timeout_ms != 0 ? timeout_ms : HOST_TIMEOUT_DEFAULT_MS) * 1000u;
    dev.n_blocks = 0;
    dev.tx_dropped = 0;
    memset(&dev.block, 0, sizeof dev.block);
    dev.block.experiment_id = r->experiment_id;
    dev.block.channels = channels;
    dev.s_tail = 0;
    dev.generated = 0;
    dev.rx_overflows_at_run = hal_rx_overflows();
    send_ack(MSG_RUN); /* before any SAMPLES */

    /* the tick is idle (phase IDLE): its state is the main loop's until phase SAMPLING */
    tick_t *t = &T;
    t->flags = flags;
    t->row_bytes = row;
    t->ring_end = (uint8_t)(SAMPLE_RING_BYTES - SAMPLE_RING_BYTES % row);
    t->setpoint_at = (channels & CHANNEL_CURRENT) ? 6u : 4u;
    dev.ring_rows = (uint8_t)(SAMPLE_RING_BYTES / row - 1u); /* one row stays empty */
    t->free_rows = dev.ring_rows;
    t->s_head = 0;
    t->row_pending = 0;
    t->limit = limit;
    t->underrun_duty = duty_clamp(r->underrun_duty, limit);
    t->overruns = 0;
    t->underruns = 0;
    t->end_fault = FAULT_NONE;
    t->tick_stopped = 0;
    t->end_next = r->n_samples + 1u; /* continuous: 0, reached after 2^32 samples */
    speed_loop_start(&t->loop, limit); /* with the CONTROL's gains */
    setpoint_ring_clear(&dev_setpoints);
    memset((uint8_t *)dev_underrun_bits, 0, sizeof dev_underrun_bits);
    generate();

    uint8_t s = hal_irq_save();
    t->last_count = hal_encoder_count();
    dev.quadrature_errors_at_run = hal_quadrature_errors(); /* with the count they belong to */
    retime((uint16_t)r->sample_period_us);
    dev.block.t0_us = tick_time() + (uint16_t)r->sample_period_us; /* the first tick's time */
    dev.last_rx_us = tick_time();
    t->phase = PHASE_SAMPLING;
    hal_irq_restore(s);
}

#define SAME_OFFSET(field) (offsetof(speed_gains_t, field) == offsetof(control_body_t, field))
typedef char gains_are_control_body[sizeof(speed_gains_t) == BODY_CONTROL && SAME_OFFSET(kp)
                                    && SAME_OFFSET(ki) && SAME_OFFSET(shift) && SAME_OFFSET(flags)
                                    && SAME_OFFSET(runaway_samples) && SAME_OFFSET(runaway_margin)
                                    ? 1 : -1];

static void command_control(const uint8_t *b)
{
    if (T.phase != PHASE_IDLE) {
        send_nack(MSG_CONTROL, NACK_BUSY);
        return;
    }
    const control_body_t *c = (const control_body_t *)b;
    if (c->kp < 0 || c->ki < 0 || c->shift > 15 || c->flags != 0) {
        send_nack(MSG_CONTROL, NACK_BAD_PARAMETER);
        return;
    }
    /* the gains are CONTROL's body (core/speed_loop.h); the tick leaves them alone while idle */
    memcpy(&T.loop.gains, b, sizeof T.loop.gains);
    dev.have_control = true;
    send_ack(MSG_CONTROL);
}

/* SETPOINTS: the values were staged as they arrived (frame_stream_byte); commit them now
 * that the CRC is good. No reply unless something is wrong. */
static void command_setpoints(const uint8_t *b, uint8_t body)
{
    uint8_t n = b[6];
    if (body != BODY_SETPOINTS_HEADER + 2u * n) {
        send_nack(MSG_SETPOINTS, NACK_BAD_LENGTH);
        return;
    }
    if (n == 0 || n > SETPOINTS_MAX || !dev.streaming || get_u16(b) != dev.run.experiment_id) {
        send_nack(MSG_SETPOINTS, NACK_BAD_PARAMETER);
        return;
    }
    if (T.phase != PHASE_SAMPLING) {
        return; /* all its samples are taken: every value is late */
    }
    uint32_t k = get_u32(b + 2);
    bool full = false;
    for (uint8_t i = 0; i < n; i++, k++) {
        if (dev.run.n_samples != 0 && k - dev.run.n_samples < 0x80000000u) {
            continue; /* beyond the experiment's last sample: the slot of sample n stays empty */
        }
        if (k < dev.run.excitation.delay) {
            continue; /* the delay's samples are 0, whatever the host sends */
        }
        full |= setpoint_commit(&dev_setpoints, k) == SETPOINT_FULL;
    }
    if (full) {
        send_nack(MSG_SETPOINTS, NACK_BUFFER_FULL);
    }
}

uint8_t frame_stream_header(uint8_t type)
{
    return type == MSG_SETPOINTS ? 1u + BODY_SETPOINTS_HEADER : 0u;
}

void frame_stream_byte(uint8_t index, uint8_t byte)
{
    if (!dev.streaming) {
        return;
    }
    if (index == 1u + BODY_SETPOINTS_HEADER) {
        dev.stage_k = get_u32(dev.rx.buf + 3);
    }
    if (!(index & 1u)) {
        dev.stage_low = byte;
    } else {
        setpoint_stage(&dev_setpoints, dev.stage_k++, (int16_t)(dev.stage_low | (byte << 8)));
    }
}

static void handle_payload(const uint8_t *p, uint8_t len)
{
    uint8_t type = p[0];
    uint8_t body = (uint8_t)(len - 1u);
    dev.last_rx_us = now_us(); /* any valid frame feeds the host-silence watchdog */
    uint8_t expected;
    switch (type) {
    case MSG_HELLO: expected = BODY_HELLO; break;
    case MSG_RUN: expected = BODY_RUN; break;
    case MSG_STOP: expected = BODY_STOP; break;
    case MSG_HEARTBEAT: expected = BODY_HEARTBEAT; break;
    case MSG_CONTROL: expected = BODY_CONTROL; break;
    case MSG_SETPOINTS:
        if (body < BODY_SETPOINTS_HEADER) {
            send_nack(type, NACK_BAD_LENGTH);
        } else {
            command_setpoints(p + 1, body);
        }
        return;
    default:
        send_nack(type, NACK_UNKNOWN_TYPE);
        return;
    }
    if (body != expected) {
        send_nack(type, NACK_BAD_LENGTH);
        return;
    }
    switch (type) {
    case MSG_HELLO:
        if (T.phase != PHASE_IDLE) {
            end_experiment(DONE_STOPPED, FAULT_NONE, 0);
        }
        send_info();
        if (dev.latched_fault != FAULT_NONE) {
            send_fault(dev.latched_fault, dev.fault_time_us);
            dev.latched_fault = FAULT_NONE;
        }
        break;
    case MSG_RUN:
        command_run(p + 1);
        break;
    case MSG_STOP:
        if (T.phase != PHASE_IDLE) {
            end_experiment(DONE_STOPPED, FAULT_NONE, 0);
        } else {
            hal_pwm_set(0);
        }
        send_ack(MSG_STOP);
        break;
    case MSG_CONTROL:
        command_control(p + 1);
        break;
    default:
        send_heartbeat();
        break;
    }
}

/* ---- entry points -------------------------------------------------------------------- */

void dev_init(uint8_t reset_fault)
{
    hal_pwm_set(0);
    T.phase = PHASE_IDLE;
    T.ticks = 0;
    dev.time_base = 0;
    dev.seen_ticks = 0;
    T.period_us = DEVICE_IDLE_PERIOD_US;
    dev.have_control = false;
    dev.streaming = false;
    tx_ring.head = 0;
    tx_ring.tail = 0;
    frame_reader_init(&dev.rx, PROTOCOL_CRC_INIT);
    latch_fault(reset_fault, 0);
    hal_sample_timer_start(DEVICE_IDLE_PERIOD_US);
}

void dev_rx_byte(uint8_t byte)
{
    switch (frame_read_byte(&dev.rx, byte)) {
    case FRAME_OK:
        handle_payload(dev.rx.buf, dev.rx.len);
        break;
    case FRAME_BAD_CRC:
        send_nack(0, NACK_BAD_CRC);
        break;
    case FRAME_TOO_LONG:
        if (dev.rx.len != 0) { /* valid, but longer than any buffered message */
            send_nack(dev.rx.buf[0], NACK_BAD_LENGTH);
        }
        break;
    default: /* bad COBS, too short, longer than any frame, empty: dropped */
        break;
    }
}

void dev_poll(void)
{
    /* Only a tick (time, samples) or a block waiting for transmit room makes work here;
     * encoder interrupts wake the loop far more often and must cost next to nothing. */
    uint8_t phase = T.phase;
    uint8_t ticks = (uint8_t)T.ticks; /* one byte: read at once */
    if (ticks == dev.seen_ticks && !dev.block_deferred && phase != PHASE_ENDED) {
        return;
    }
    uint8_t s = hal_irq_save();
    fold_ticks();
    hal_irq_restore(s);
    if (phase == PHASE_IDLE) {
        return;
    }
    if (phase != PHASE_ENDED) {
        uint32_t now = now_us();
        if (now - dev.last_rx_us >= dev.host_timeout_us) {
            end_experiment(DONE_FAULT, FAULT_HOST_TIMEOUT, now);
            return;
        }
    }
    generate();
    pack_blocks(false);
    if (phase == PHASE_ENDED) {
        /* all samples taken, or the tick stopped on a fault: its time is the tick of the
         * sample it stopped at */
        uint8_t fault = T.end_fault;
        s = hal_irq_save();
        uint32_t k = setpoint_next(&dev_setpoints) - 1u;
        hal_irq_restore(s);
        /* from the next block's first sample: its rows, and that sample, are still here */
        uint8_t after = (uint8_t)(k - dev.block.k0);
        end_experiment(fault != FAULT_NONE ? DONE_FAULT : DONE_COMPLETE, fault,
                       dev.block.t0_us + (uint32_t)after * T.period_us);
    }
}

int16_t dev_tx_pop(void)
{
    uint8_t tail = tx_ring.tail;
    if (tail == tx_ring.head) {
        return -1;
    }
    uint8_t byte = tx_ring.data[tail];
    tx_ring.tail = (uint8_t)(tail + 1u); /* frees the byte for the main loop */
    return byte;
}

bool dev_idle(void)
{
    /* a block waiting for transmit room sleeps too: the UART interrupt wakes the loop */
    return (uint8_t)T.ticks == dev.seen_ticks && T.phase != PHASE_ENDED;
}
