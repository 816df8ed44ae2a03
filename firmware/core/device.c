#include "device.h"

#include "excitation.h"
#include "frame.h"
#include "hal.h"
#include "protocol.h"

#if DEVICE_IDLE_PERIOD_US < HAL_SAMPLE_PERIOD_MIN_US || DEVICE_IDLE_PERIOD_US > HAL_SAMPLE_PERIOD_MAX_US
#error "DEVICE_IDLE_PERIOD_US is outside the port's sample period range"
#endif

/* Experiment phase, written by the main loop and the sample interrupt. */
enum {
    PHASE_IDLE = 0,   /* no experiment; output zero */
    PHASE_SAMPLING,   /* the tick applies u[k] and records (u[k], dcount) */
    PHASE_LAST,       /* all samples taken: the next tick zeroes the output */
    PHASE_ENDED       /* sampling over; the main loop drains samples, sends DONE */
};

typedef struct {
    int16_t u;
    int16_t dcount;
} sample_t;

typedef struct {
    /* Shared with the sample interrupt. Volatile: what one side writes while the other may
     * run. The rest belongs to the tick while an experiment runs; the main loop sets it up
     * only while the tick leaves it alone (phase IDLE) or with interrupts disabled. */
    volatile uint32_t time_us;  /* device clock at the last tick */
    volatile uint8_t phase;
    volatile uint8_t ticked;    /* a tick since the main loop last looked */
    volatile uint8_t s_head;    /* sample ring: written by the tick */
    volatile uint8_t s_tail;    /* sample ring: written by the main loop, checked by the tick */
    volatile uint16_t overruns;
    uint16_t period_us;
    uint16_t n_samples;
    volatile uint16_t n_taken;  /* samples recorded by the tick */
    int16_t next_duty;
    int16_t last_count;
    volatile uint32_t t_first;  /* device time of sample 0, written by the tick */
    excitation_t excitation;
    volatile sample_t samples[SAMPLE_RING_SIZE]; /* the main loop reads them after s_head */

    /* main loop only */
    uint16_t experiment_id;
    uint16_t seq;
    uint16_t n_packed;
    uint16_t tx_dropped;
    uint8_t block_size;
    bool block_deferred;        /* a whole block waits for transmit room */
    uint8_t end_reason;
    uint8_t end_fault;
    uint16_t host_timeout_ms;
    uint32_t last_rx_us;
    uint8_t latched_fault;
    uint32_t fault_time_us;
    frame_reader_t rx;
    uint16_t rx_overflows_at_run;      /* the port's counters when the experiment began */
    uint16_t quadrature_errors_at_run;
} device_t;

static device_t dev;
static tx_ring_t tx_ring; /* bytes for the UART: the transmit interrupt takes them (dev_tx_pop) */
dev_counters_t dev_counters;
dev_experiment_counters_t dev_experiment_counters;

/* ---- time ---------------------------------------------------------------------------- */

static uint32_t now_us(void)
{
    uint8_t s = hal_irq_save();
    uint32_t t = dev.time_us + hal_sample_timer_elapsed_us();
    hal_irq_restore(s);
    return t;
}

/* Restart the tick at a new period without losing device time. Interrupts disabled. */
static void retime(uint16_t period_us)
{
    dev.time_us += hal_sample_timer_elapsed_us();
    dev.period_us = period_us;
    hal_sample_timer_start(period_us);
}

/* ---- replies (always delivered: wait for room) --------------------------------------- */

static void reply_begin(frame_writer_t *w, uint8_t payload_len, uint8_t type)
{
    while (tx_ring_free(&tx_ring) < FRAME_ENCODED_MAX(payload_len)) {
        hal_tx_kick();
        hal_tx_wait();
    }
    frame_begin(w, &tx_ring);
    frame_put(w, type);
}

static void reply_end(frame_writer_t *w)
{
    frame_end(w); /* room was reserved by reply_begin() */
    hal_tx_kick();
}

static void send_ack(uint8_t type)
{
    frame_writer_t w;
    reply_begin(&w, 2, MSG_ACK);
    frame_put(&w, type);
    reply_end(&w);
}

static void send_nack(uint8_t type, uint8_t error)
{
    frame_writer_t w;
    reply_begin(&w, 3, MSG_NACK);
    frame_put(&w, type);
    frame_put(&w, error);
    reply_end(&w);
}

static void send_fault(uint8_t code, uint32_t time_us)
{
    frame_writer_t w;
    reply_begin(&w, 6, MSG_FAULT);
    frame_put(&w, code);
    frame_put_u32(&w, time_us);
    reply_end(&w);
}

static void send_info(void)
{
    frame_writer_t w;
    reply_begin(&w, 25, MSG_INFO);
    frame_put(&w, PROTOCOL_VERSION);
    frame_put(&w, FW_VERSION_MAJOR);
    frame_put(&w, FW_VERSION_MINOR);
    frame_put(&w, FW_VERSION_PATCH);
    frame_put_u32(&w, HAL_CLOCK_HZ);
    frame_put_u32(&w, HAL_SAMPLE_PERIOD_MIN_US);
    frame_put_u32(&w, HAL_SAMPLE_PERIOD_MAX_US);
    frame_put_u16(&w, DEVICE_ENCODER_CPR);
    frame_put_u16(&w, HAL_PWM_MAX);
    frame_put_u16(&w, DEVICE_SUPPLY_MV);
    frame_put(&w, MAX_BLOCK);
    frame_put(&w, dev.latched_fault);
    reply_end(&w);
}

static void send_heartbeat(void)
{
    uint8_t state = STATE_IDLE;
    if (dev.phase != PHASE_IDLE) {
        state = STATE_RUNNING;
    } else if (dev.latched_fault != FAULT_NONE) {
        state = STATE_FAULT;
    }
    frame_writer_t w;
    reply_begin(&w, 6, MSG_HEARTBEAT);
    frame_put_u32(&w, now_us());
    frame_put(&w, state);
    reply_end(&w);
}

static void send_done(void)
{
    frame_writer_t w;
    reply_begin(&w, 12, MSG_DONE);
    frame_put_u16(&w, dev.experiment_id);
    frame_put_u16(&w, dev.n_taken);
    frame_put_u16(&w, dev.seq);
    frame_put_u16(&w, dev.overruns);
    frame_put_u16(&w, dev.tx_dropped);
    frame_put(&w, dev.end_reason);
    reply_end(&w);
}

static void latch_fault(uint8_t code, uint32_t time_us)
{
    dev.latched_fault = code;
    dev.fault_time_us = time_us;
}

/* ---- sample blocks ------------------------------------------------------------------- */

static uint8_t samples_ready(void)
{
    return (uint8_t)((dev.s_head - dev.s_tail) & (SAMPLE_RING_SIZE - 1u));
}

/* Send (or, when the link cannot keep up, drop and count) one SAMPLES message of n samples. */
static void send_block(uint8_t n)
{
    uint8_t payload = (uint8_t)(12u + 4u * n);
    uint8_t tail = dev.s_tail;
    if (tx_ring_free(&tx_ring) >= FRAME_ENCODED_MAX(payload)) {
        frame_writer_t w;
        frame_begin(&w, &tx_ring);
        frame_put(&w, MSG_SAMPLES);
        frame_put_u16(&w, dev.experiment_id);
        frame_put_u16(&w, dev.seq);
        frame_put_u32(&w, dev.t_first + (uint32_t)dev.n_packed * dev.period_us);
        frame_put_u16(&w, dev.n_packed);
        frame_put(&w, n);
        for (uint8_t i = 0; i < n; i++) {
            const volatile sample_t *s = &dev.samples[(tail + i) & (SAMPLE_RING_SIZE - 1u)];
            frame_put_u16(&w, (uint16_t)s->u);
            frame_put_u16(&w, (uint16_t)s->dcount);
        }
        frame_end(&w);
        hal_tx_kick();
    } else {
        dev.tx_dropped++;
    }
    dev.s_tail = (uint8_t)((tail + n) & (SAMPLE_RING_SIZE - 1u)); /* frees the slots for the tick */
    dev.n_packed += n;
    dev.seq++;
}

/* Pack whole blocks (and the last, shorter one). While sampling, a block that does not fit
 * the transmit ring waits as long as the sample ring has room; then it is dropped and
 * counted. With drain set (sampling over) every block waits for room. */
static void pack_blocks(bool drain)
{
    dev.block_deferred = false;
    for (;;) {
        uint8_t ready = samples_ready();
        uint8_t n = dev.block_size;
        if (drain) {
            if (ready == 0) {
                return;
            }
            if (n > ready) {
                n = ready;
            }
        } else {
            if ((uint16_t)(dev.n_samples - dev.n_packed) < n) {
                n = (uint8_t)(dev.n_samples - dev.n_packed);
            }
            if (n == 0 || ready < n) {
                return;
            }
        }
        uint8_t payload = (uint8_t)(12u + 4u * n);
        bool fits = tx_ring_free(&tx_ring) >= FRAME_ENCODED_MAX(payload);
        if (!fits) {
            if (drain) {
                hal_tx_kick();
                hal_tx_wait();
                continue;
            }
            if (ready < SAMPLE_RING_SIZE - 1u - MAX_BLOCK) {
                dev.block_deferred = true; /* the UART is busy with earlier blocks: later */
                return;
            }
        }
        send_block(n);
    }
}

/* Stop sampling now (output zero), send what was recorded, then FAULT (if any) and DONE. */
static void end_experiment(uint8_t reason, uint8_t fault)
{
    uint8_t s = hal_irq_save();
    if (dev.phase == PHASE_SAMPLING || dev.phase == PHASE_LAST) {
        dev.phase = PHASE_ENDED;
        hal_pwm_set(0);
    }
    hal_irq_restore(s);
    /* the encoder matters while samples are taken; the receiver until DONE */
    dev_experiment_counters.quadrature_errors =
        (uint16_t)(hal_quadrature_errors() - dev.quadrature_errors_at_run);
    pack_blocks(true);
    if (fault != FAULT_NONE) {
        uint32_t t = now_us();
        latch_fault(fault, t);
        send_fault(fault, t);
    }
    dev.end_reason = reason;
    dev_experiment_counters.rx_overflows = (uint16_t)(hal_rx_overflows() - dev.rx_overflows_at_run);
    send_done();
    s = hal_irq_save();
    dev.phase = PHASE_IDLE;
    retime(DEVICE_IDLE_PERIOD_US);
    hal_irq_restore(s);
}

/* ---- commands ------------------------------------------------------------------------ */

static uint16_t get_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (p[1] << 8));
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)get_u16(p) | ((uint32_t)get_u16(p + 2) << 16);
}

static void command_run(const uint8_t *b)
{
    if (dev.phase != PHASE_IDLE) {
        send_nack(MSG_RUN, NACK_BUSY);
        return;
    }
    uint32_t period = get_u32(b + 2);
    uint16_t n = get_u16(b + 6);
    uint8_t block = b[8];
    uint16_t limit = get_u16(b + 9);
    uint8_t kind = b[13];
    uint8_t order = b[18];
    uint16_t seed = get_u16(b + 21);
    uint16_t clock = get_u16(b + 23);
    bool ok = period >= HAL_SAMPLE_PERIOD_MIN_US && period <= HAL_SAMPLE_PERIOD_MAX_US && n >= 1
              && block >= 1 && block <= MAX_BLOCK;
    if (kind == EXCITATION_PRBS) {
        ok = ok && order >= 2 && order <= 16 && seed != 0 && clock != 0;
    } else if (kind != EXCITATION_STEP) {
        ok = false;
    }
    if (!ok) {
        send_nack(MSG_RUN, NACK_BAD_PARAMETER);
        return;
    }
    excitation_t *e = &dev.excitation;
    e->kind = kind;
    e->delay = get_u16(b + 14);
    e->level = (int16_t)get_u16(b + 16);
    e->taps = get_u16(b + 19);
    e->state = seed;
    e->clock_period = clock;
    e->clock_count = 0;
    e->low = (int16_t)get_u16(b + 25);
    e->high = (int16_t)get_u16(b + 27);
    e->limit = (int16_t)(limit < HAL_PWM_MAX ? limit : HAL_PWM_MAX);
    e->k = 0;
    dev.experiment_id = get_u16(b);
    dev.n_samples = n;
    dev.block_size = block;
    dev.host_timeout_ms = get_u16(b + 11);
    if (dev.host_timeout_ms == 0) {
        dev.host_timeout_ms = HOST_TIMEOUT_DEFAULT_MS;
    }
    dev.seq = 0;
    dev.n_packed = 0;
    dev.tx_dropped = 0;
    dev_experiment_counters.rx_overflows = 0;
    dev_experiment_counters.quadrature_errors = 0;
    dev.rx_overflows_at_run = hal_rx_overflows();
    send_ack(MSG_RUN); /* before any SAMPLES */

    uint8_t s = hal_irq_save();
    dev.s_head = 0;
    dev.s_tail = 0;
    dev.n_taken = 0;
    dev.overruns = 0;
    dev.next_duty = excitation_next(e);
    dev.last_count = hal_encoder_count();
    dev.quadrature_errors_at_run = hal_quadrature_errors(); /* with the count they belong to */
    retime((uint16_t)period);
    dev.last_rx_us = dev.time_us;
    dev.phase = PHASE_SAMPLING;
    hal_irq_restore(s);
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
        if (dev.phase != PHASE_IDLE) {
            end_experiment(DONE_STOPPED, FAULT_NONE);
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
        if (dev.phase != PHASE_IDLE) {
            end_experiment(DONE_STOPPED, FAULT_NONE);
        } else {
            hal_pwm_set(0);
        }
        send_ack(MSG_STOP);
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
    dev.phase = PHASE_IDLE;
    dev.time_us = 0;
    dev.period_us = DEVICE_IDLE_PERIOD_US;
    tx_ring.head = 0;
    tx_ring.tail = 0;
    frame_reader_init(&dev.rx);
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
        dev_counters.rx_bad_crc++;
        send_nack(0, NACK_BAD_CRC);
        break;
    case FRAME_BAD_COBS:
    case FRAME_TOO_SHORT:
    case FRAME_TOO_LONG:
        dev_counters.rx_bad_frame++;
        break;
    default:
        break;
    }
}

void dev_poll(void)
{
    /* Only a tick (time, samples) or a block waiting for transmit room makes work here;
     * encoder interrupts wake the loop far more often and must cost next to nothing. */
    uint8_t phase = dev.phase;
    if (!dev.ticked && !dev.block_deferred && phase != PHASE_ENDED) {
        return;
    }
    dev.ticked = 0;
    if (phase == PHASE_IDLE) {
        return;
    }
    if (phase != PHASE_ENDED
        && now_us() - dev.last_rx_us >= (uint32_t)dev.host_timeout_ms * 1000u) {
        end_experiment(DONE_FAULT, FAULT_HOST_TIMEOUT);
        return;
    }
    pack_blocks(false);
    if (phase == PHASE_ENDED) {
        /* all samples taken (or the tick ran out of sample ring) */
        end_experiment(dev.overruns ? DONE_FAULT : DONE_COMPLETE,
                       dev.overruns ? FAULT_OVERRUN : FAULT_NONE);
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
    return !dev.ticked && dev.phase != PHASE_ENDED;
}

void dev_tick(int16_t encoder_count)
{
    uint32_t t = dev.time_us + dev.period_us;
    dev.time_us = t;
    dev.ticked = 1;
    uint8_t phase = dev.phase;
    if (phase == PHASE_SAMPLING) {
        int16_t u = dev.next_duty;
        hal_pwm_set(u);
        int16_t dcount = (int16_t)(encoder_count - dev.last_count);
        dev.last_count = encoder_count;
        uint8_t head = dev.s_head;
        uint8_t next = (uint8_t)((head + 1u) & (SAMPLE_RING_SIZE - 1u));
        if (next == dev.s_tail) {
            /* the main loop fell behind: stop rather than lose a sample silently */
            dev.overruns++;
            hal_pwm_set(0);
            dev.phase = PHASE_ENDED;
            return;
        }
        if (dev.n_taken == 0) {
            dev.t_first = t;
        }
        dev.samples[head].u = u;
        dev.samples[head].dcount = dcount;
        dev.s_head = next;
        if (++dev.n_taken == dev.n_samples) {
            dev.phase = PHASE_LAST;
        } else {
            dev.next_duty = excitation_next(&dev.excitation);
        }
    } else if (phase == PHASE_LAST) {
        hal_pwm_set(0);
        dev.phase = PHASE_ENDED;
    }
}
