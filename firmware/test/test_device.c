/* The device of core/device.c and core/tick.c on the fake chip of test/fake_hal.c: protocol
 * v2 message by message, experiment by experiment, byte by byte on the wire. */
#include <inttypes.h>
#include <stdlib.h>
#include <string.h>

#include "../core/crc16.h"
#include "../core/device.h"
#include "../core/frame.h"
#include "../core/protocol.h"
#include "../core/setpoints.h"
#include "../core/tick.h"
#include "check.h"
#include "fake_hal.h"
#include "hal_port.h"

/* ---- the host end of the wire ----------------------------------------------------------- */

typedef struct {
    uint8_t p[256];
    uint8_t len;
} message_t;

#define MAX_MESSAGES 4096
static message_t messages[MAX_MESSAGES];
static int n_messages;

/* Decode everything the device sent since the last call (its frames: v2 CRC). */
static void collect(void)
{
    fake_uart_drain();
    static uint8_t big[300];
    size_t start = 0;
    n_messages = 0;
    for (size_t i = 0; i < fake_wire_len; i++) {
        if (fake_wire[i] != 0) {
            continue;
        }
        size_t n = i - start, out = 0, in = 0;
        memcpy(big, fake_wire + start, n);
        while (in < n) {
            uint8_t code = big[in++];
            for (uint8_t j = 1; j < code && in < n; j++) {
                big[out++] = big[in++];
            }
            if (code != 0xFF && in < n) {
                big[out++] = 0;
            }
        }
        CHECK(out >= 3, "device frame of %zu bytes", out);
        uint16_t crc = (uint16_t)(big[out - 2] | (big[out - 1] << 8));
        CHECK(crc16(big, out - 2, CRC16_INIT_V2) == crc, "device frame with a bad v2 CRC");
        CHECK(out - 2 <= MAX_PAYLOAD, "device frame of %zu payload bytes", out - 2);
        if (n_messages < MAX_MESSAGES) {
            memcpy(messages[n_messages].p, big, out - 2);
            messages[n_messages].len = (uint8_t)(out - 2);
            n_messages++;
        }
        start = i + 1;
    }
    CHECK(start == fake_wire_len, "device left a partial frame");
    fake_wire_len = 0;
}

static void host_send_framed(const uint8_t *payload, size_t n, uint16_t crc_init)
{
    uint8_t frame[300];
    size_t len = encode_frame(payload, n, frame, crc_init);
    for (size_t i = 0; i < len; i++) {
        dev_rx_byte(frame[i]);
    }
}

static void host_send(const uint8_t *payload, size_t n)
{
    host_send_framed(payload, n, CRC16_INIT_V2);
}

static void send1(uint8_t type)
{
    host_send(&type, 1);
}

typedef struct {
    uint16_t id;
    uint32_t period, n;
    uint8_t block;
    uint16_t limit, timeout;
    uint8_t mode, channels, kind;
    uint32_t repeat;
    uint16_t delay;
    int16_t low, high;
    uint8_t order;
    uint16_t taps, seed, clock;
    int16_t underrun;
} run_t;

/* RUN v2, laid out by the spec's offsets (not by core/protocol.h's struct) */
static void send_run(const run_t *r)
{
    uint8_t p[1 + 37];
    p[0] = MSG_RUN;
    uint8_t *b = p + 1;
    put16(b + 0, r->id);
    put32(b + 2, r->period);
    put32(b + 6, r->n);
    b[10] = r->block;
    put16(b + 11, r->limit);
    put16(b + 13, r->timeout);
    b[15] = r->mode;
    b[16] = r->channels;
    b[17] = r->kind;
    put32(b + 18, r->repeat);
    put16(b + 22, r->delay);
    put16(b + 24, (uint16_t)r->low);
    put16(b + 26, (uint16_t)r->high);
    b[28] = r->order;
    put16(b + 29, r->taps);
    put16(b + 31, r->seed);
    put16(b + 33, r->clock);
    put16(b + 35, (uint16_t)r->underrun);
    host_send(p, sizeof p);
}

static void send_control(int kp, int ki, int shift, int flags, int samples, int margin)
{
    uint8_t p[11];
    p[0] = MSG_CONTROL;
    put16(p + 1, (uint16_t)kp);
    put16(p + 3, (uint16_t)ki);
    p[5] = (uint8_t)shift;
    p[6] = (uint8_t)flags;
    put16(p + 7, (uint16_t)samples);
    put16(p + 9, (uint16_t)margin);
    host_send(p, sizeof p);
}

static void send_setpoints(uint16_t id, uint32_t k0, const int16_t *v, int n)
{
    uint8_t p[1 + 7 + 2 * 120];
    p[0] = MSG_SETPOINTS;
    put16(p + 1, id);
    put32(p + 3, k0);
    p[7] = (uint8_t)n;
    for (int i = 0; i < n; i++) {
        put16(p + 8 + 2 * i, (uint16_t)v[i]);
    }
    host_send(p, (size_t)(8 + 2 * n));
}

static void start_device(uint8_t reset_fault)
{
    fake_reset();
    dev_init(reset_fault);
}

static void expect_message(int i, const uint8_t *want, uint8_t len, const char *what)
{
    CHECK(i < n_messages && messages[i].len == len && memcmp(messages[i].p, want, len) == 0,
          "%s: message %d of %d (type 0x%02x, %u bytes)", what, i, n_messages,
          i < n_messages ? messages[i].p[0] : 0, i < n_messages ? messages[i].len : 0);
}

static void expect_nack(uint8_t type, uint8_t error, const char *what)
{
    collect();
    const uint8_t want[] = {MSG_NACK, type, error};
    expect_message(0, want, 3, what);
}

static const run_t STEP_RUN = {1, 1000, 100, 10, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_STEP, 0, 0,
                               0, 100, 0, 0, 0, 0, 0};

/* ---- an experiment on the fake chip ---------------------------------------------------- */

#define MAX_ROWS 20000
typedef struct {
    /* the rows received, by sample index */
    int16_t u[MAX_ROWS], dcount[MAX_ROWS], setpoint[MAX_ROWS];
    uint16_t current[MAX_ROWS];
    int rows;
    int blocks;
    int16_t pwm_at[MAX_ROWS + 10]; /* the duty on the pins after tick k */
    uint16_t current_at[MAX_ROWS + 10]; /* the current the conversion of tick k sampled */
    uint8_t done[1 + BODY_DONE];
    bool got_done;
    uint16_t last_underruns; /* the last SAMPLES header's */
    uint32_t t_first;        /* device time of sample 0, from the first block */
    message_t others[64];
    int n_others;
    int ticks;
} experiment_t;

typedef int16_t (*encoder_model_t)(int tick, int16_t duty);

static int16_t encoder_ramp(int tick, int16_t duty)
{
    (void)duty;
    return (int16_t)(tick % 7);
}

static experiment_t ex;

static void take_messages(experiment_t *e, const run_t *r)
{
    int row = r->channels & CHANNEL_CURRENT ? 6 : 4;
    if (r->channels & CHANNEL_SETPOINT) {
        row += 2;
    }
    for (int i = 0; i < n_messages; i++) {
        const uint8_t *p = messages[i].p;
        if (p[0] == MSG_SAMPLES) {
            uint16_t id = u16_at(p + 1), seq = u16_at(p + 3);
            uint32_t t0 = u32_at(p + 5), k0 = u32_at(p + 9);
            uint8_t n = p[13], channels = p[14];
            CHECK(id == r->id, "SAMPLES of experiment %u", id);
            CHECK(seq == (uint16_t)e->blocks, "seq %u, expected %d", seq, e->blocks);
            CHECK(k0 == (uint32_t)e->rows, "k0 %u, expected %d", k0, e->rows);
            if (e->blocks == 0) {
                e->t_first = t0;
            }
            CHECK(t0 == e->t_first + k0 * r->period, "t0 %u for k0 %u", t0, k0);
            CHECK(channels == r->channels, "channels %u", channels);
            CHECK(messages[i].len == SAMPLES_HEADER + n * row, "SAMPLES of %u bytes, n %u",
                  messages[i].len, n);
            e->last_underruns = u16_at(p + 15);
            for (int j = 0; j < n && e->rows < MAX_ROWS; j++) {
                const uint8_t *q = p + SAMPLES_HEADER + row * j;
                e->u[e->rows] = (int16_t)u16_at(q);
                e->dcount[e->rows] = (int16_t)u16_at(q + 2);
                int at = 4;
                if (r->channels & CHANNEL_CURRENT) {
                    e->current[e->rows] = u16_at(q + 4);
                    at = 6;
                }
                if (r->channels & CHANNEL_SETPOINT) {
                    e->setpoint[e->rows] = (int16_t)u16_at(q + at);
                }
                e->rows++;
            }
            e->blocks++;
        } else if (p[0] == MSG_DONE) {
            CHECK(messages[i].len == 1 + BODY_DONE, "DONE of %u bytes", messages[i].len);
            memcpy(e->done, p, sizeof e->done);
            e->got_done = true;
        } else if (p[0] != MSG_HEARTBEAT && e->n_others < 64) {
            e->others[e->n_others++] = messages[i];
        }
    }
}

/* Run r for up to ticks ticks (stopping 3 ticks after DONE): the encoder count at tick k is
 * the sum of model(k, duty); the current sensor reads current(k) at tick k; the host sends
 * HEARTBEAT every 10 ticks and calls feed (if any) before each tick. */
typedef void (*feeder_t)(int tick);
static void run_experiment(experiment_t *e, const run_t *r, int ticks, encoder_model_t model,
                           uint16_t (*current)(int), feeder_t feed)
{
    memset(e, 0, sizeof *e);
    send_run(r);
    collect();
    const uint8_t ack_run[] = {MSG_ACK, MSG_RUN};
    expect_message(0, ack_run, 2, "RUN");
    int after_done = 0;
    for (int tick = 0; tick < ticks && after_done < 3; tick++) {
        if (feed) {
            feed(tick);
        }
        fake_encoder = (int16_t)(fake_encoder + model(tick, fake_pwm));
        fake_current = current ? current(tick) : (uint16_t)(tick * 3 + 1);
        if (tick < MAX_ROWS + 10) {
            e->current_at[tick] = fake_current;
        }
        fake_tick();
        if (tick < MAX_ROWS + 10) {
            e->pwm_at[tick] = fake_pwm;
        }
        dev_poll();
        if (tick % 10 == 0) {
            send1(MSG_HEARTBEAT);
        }
        collect();
        take_messages(e, r);
        if (e->got_done) {
            after_done++;
        }
        e->ticks = tick + 1;
    }
}

static uint32_t done_n_samples(const experiment_t *e) { return u32_at(e->done + 3); }
static uint32_t done_n_blocks(const experiment_t *e) { return u32_at(e->done + 7); }
static uint16_t done_overruns(const experiment_t *e) { return u16_at(e->done + 11); }
static uint16_t done_tx_dropped(const experiment_t *e) { return u16_at(e->done + 13); }
static uint16_t done_rx_overflows(const experiment_t *e) { return u16_at(e->done + 15); }
static uint16_t done_quadrature(const experiment_t *e) { return u16_at(e->done + 17); }
static uint16_t done_underruns(const experiment_t *e) { return u16_at(e->done + 19); }
static uint8_t done_reason(const experiment_t *e) { return e->done[21]; }

/* ---- messages -------------------------------------------------------------------------- */

static void test_hello_info(void)
{
    start_device(FAULT_NONE);
    CHECK(fake_pwm == 0, "power-on duty %d", fake_pwm);
    CHECK(fake_timer_period_us == DEVICE_IDLE_PERIOD_US, "idle tick %u", fake_timer_period_us);
    collect();
    CHECK(n_messages == 0, "device spoke first (%d messages)", n_messages);
    const uint8_t hello[] = {MSG_HELLO, 2};
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 1 && messages[0].len == 1 + BODY_INFO && messages[0].p[0] == MSG_INFO,
          "no INFO v2 (%d messages, %u bytes)", n_messages, messages[0].len);
    const uint8_t *p = messages[0].p;
    CHECK(p[1] == PROTOCOL_VERSION && p[1] == 2, "protocol %u", p[1]);
    CHECK(p[2] == FW_VERSION_MAJOR && p[3] == FW_VERSION_MINOR && p[4] == FW_VERSION_PATCH, "fw");
    /* the chip's figures are the port's (test/hal_port.h), not an Uno's */
    CHECK(u32_at(p + 5) == HAL_CLOCK_HZ, "clock %u", u32_at(p + 5));
    CHECK(u32_at(p + 9) == HAL_SAMPLE_PERIOD_MIN_US && u32_at(p + 13) == HAL_SAMPLE_PERIOD_MAX_US,
          "periods %u %u", u32_at(p + 9), u32_at(p + 13));
    CHECK(u16_at(p + 17) == DEVICE_ENCODER_CPR && u16_at(p + 19) == HAL_PWM_MAX
              && u16_at(p + 21) == DEVICE_SUPPLY_MV, "calibration");
    CHECK(p[23] == MAX_BLOCK && p[24] == 0, "max_block %u last_fault %u", p[23], p[24]);
    /* v2: capabilities, setpoint buffer, the current sensor's calibration */
    CHECK(p[25] == (CAPABILITY_CURRENT | CAPABILITY_STREAM | CAPABILITY_CLOSED_LOOP
                    | CAPABILITY_CONTINUOUS), "capabilities 0x%02x", p[25]);
    CHECK(u16_at(p + 26) == SETPOINT_RING_SIZE, "setpoint_buffer %u", u16_at(p + 26));
    CHECK(u16_at(p + 28) == DEVICE_CURRENT_REF_MV, "current_ref_mv %u", u16_at(p + 28));
    CHECK(p[30] == HAL_ADC_BITS, "current_adc_bits %u", p[30]);
    CHECK(u16_at(p + 31) == DEVICE_CURRENT_MV_PER_A, "current_mv_per_a %u", u16_at(p + 31));
    CHECK((int16_t)u16_at(p + 33) == DEVICE_CURRENT_ZERO_MV, "current_zero_mv %d",
          (int16_t)u16_at(p + 33));
    CHECK(p[35] == DEVICE_CURRENT_SENSE, "current_sense %u", p[35]);

    /* the negotiation: HELLO framed as v1 fails the v2 CRC (NACK in v2 framing, which the
     * host ignores); HELLO asking for v1 in v2 framing still gets the v2 INFO */
    const uint8_t hello1[] = {MSG_HELLO, 1};
    host_send_framed(hello1, sizeof hello1, CRC16_INIT_V1);
    expect_nack(0, NACK_BAD_CRC, "HELLO framed as v1");
    host_send(hello1, sizeof hello1);
    collect();
    CHECK(n_messages == 1 && messages[0].p[0] == MSG_INFO && messages[0].p[1] == 2,
          "HELLO(1) in v2 framing");

    /* a watchdog reset is reported once, after INFO */
    start_device(FAULT_WATCHDOG_RESET);
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 2 && messages[0].p[24] == FAULT_WATCHDOG_RESET, "INFO.last_fault");
    CHECK(n_messages == 2 && messages[1].p[0] == MSG_FAULT && messages[1].p[1] == FAULT_WATCHDOG_RESET
              && messages[1].len == 1 + BODY_FAULT, "no FAULT(WATCHDOG_RESET)");
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 1 && messages[0].p[24] == 0, "fault not cleared by HELLO");

    /* HEARTBEAT v2 while idle: time, state, stream level 0, underruns 0 */
    fake_elapsed_us = 345;
    send1(MSG_HEARTBEAT);
    collect();
    CHECK(n_messages == 1 && messages[0].len == 1 + BODY_DEVICE_HEARTBEAT
              && messages[0].p[5] == STATE_IDLE && u32_at(messages[0].p + 1) == 345
              && u16_at(messages[0].p + 6) == 0 && u16_at(messages[0].p + 8) == 0,
          "HEARTBEAT v2 idle: %d messages, len %u state %u time %u", n_messages, messages[0].len, messages[0].p[5], u32_at(messages[0].p + 1));
}

static void test_bad_frames(void)
{
    start_device(FAULT_NONE);
    uint8_t frame[64];
    const uint8_t stop[] = {MSG_STOP};
    size_t n = encode_frame(stop, 1, frame, CRC16_INIT_V2);
    frame[2] ^= 0x01;
    for (size_t i = 0; i < n; i++) {
        dev_rx_byte(frame[i]);
    }
    expect_nack(0, NACK_BAD_CRC, "bad CRC");
    /* a frame whose COBS is cut short, and one too short for a CRC: dropped without a word */
    const uint8_t bad_cobs[] = {0x09, 0x04, 0x74, 0xa1, 0x00, 0x02, 0x04, 0x00};
    for (size_t i = 0; i < sizeof bad_cobs; i++) {
        dev_rx_byte(bad_cobs[i]);
    }
    collect();
    CHECK(n_messages == 0, "bad COBS or short frames answered: %d messages", n_messages);
    const uint8_t unknown[] = {0x1F, 1, 2};
    host_send(unknown, sizeof unknown);
    expect_nack(0x1F, NACK_UNKNOWN_TYPE, "unknown type");
    send1(MSG_INFO);
    expect_nack(MSG_INFO, NACK_UNKNOWN_TYPE, "INFO from the host");
    const uint8_t long_stop[] = {MSG_STOP, 0};
    host_send(long_stop, sizeof long_stop);
    expect_nack(MSG_STOP, NACK_BAD_LENGTH, "STOP with a body");
    const uint8_t short_run[] = {MSG_RUN, 1, 2, 3};
    host_send(short_run, sizeof short_run);
    expect_nack(MSG_RUN, NACK_BAD_LENGTH, "short RUN");
    const uint8_t short_control[] = {MSG_CONTROL, 1, 2, 3};
    host_send(short_control, sizeof short_control);
    expect_nack(MSG_CONTROL, NACK_BAD_LENGTH, "short CONTROL");
    const uint8_t short_setpoints[] = {MSG_SETPOINTS, 1, 0, 0};
    host_send(short_setpoints, sizeof short_setpoints);
    expect_nack(MSG_SETPOINTS, NACK_BAD_LENGTH, "short SETPOINTS");
    uint8_t sp[1 + 7 + 4] = {MSG_SETPOINTS, 1, 0, 0, 0, 0, 0, 3}; /* n 3, two values */
    host_send(sp, sizeof sp);
    expect_nack(MSG_SETPOINTS, NACK_BAD_LENGTH, "SETPOINTS shorter than its n");
    int16_t values[2] = {1, 2};
    send_setpoints(1, 0, values, 2);
    expect_nack(MSG_SETPOINTS, NACK_BAD_PARAMETER, "SETPOINTS with no experiment");
    /* a valid frame longer than RUN's, not SETPOINTS: its body length is wrong; the same
     * with a bad CRC is a CRC error */
    uint8_t big[60];
    memset(big, 0x33, sizeof big);
    big[0] = MSG_HEARTBEAT;
    host_send(big, sizeof big);
    expect_nack(MSG_HEARTBEAT, NACK_BAD_LENGTH, "long frame");
    uint8_t big_frame[80];
    size_t nb = encode_frame(big, sizeof big, big_frame, CRC16_INIT_V2);
    big_frame[nb - 2] ^= 0x01; /* the CRC's high byte */
    for (size_t i = 0; i < nb; i++) {
        dev_rx_byte(big_frame[i]);
    }
    expect_nack(0, NACK_BAD_CRC, "long frame with a bad CRC");
    /* garbage without delimiter then a good frame: the garbage is discarded */
    for (int i = 0; i < 300; i++) {
        dev_rx_byte((uint8_t)(0x55 + i % 100));
    }
    dev_rx_byte(0);
    send1(MSG_HEARTBEAT);
    collect();
    CHECK(n_messages == 1 && messages[0].p[0] == MSG_HEARTBEAT && messages[0].p[5] == STATE_IDLE,
          "no HEARTBEAT after garbage");
    send1(MSG_STOP);
    collect();
    const uint8_t ack_stop[] = {MSG_ACK, MSG_STOP};
    expect_message(0, ack_stop, 2, "STOP idle");
}

static void test_control(void)
{
    start_device(FAULT_NONE);
    send_control(-1, 10, 4, 0, 0, 0);
    expect_nack(MSG_CONTROL, NACK_BAD_PARAMETER, "negative kp");
    send_control(10, -5, 4, 0, 0, 0);
    expect_nack(MSG_CONTROL, NACK_BAD_PARAMETER, "negative ki");
    send_control(10, 5, 16, 0, 0, 0);
    expect_nack(MSG_CONTROL, NACK_BAD_PARAMETER, "shift 16");
    send_control(10, 5, 4, 1, 0, 0);
    expect_nack(MSG_CONTROL, NACK_BAD_PARAMETER, "reserved flags");
    /* closed loop before any CONTROL: NO_CONTROLLER */
    run_t r = STEP_RUN;
    r.mode = MODE_CLOSED_LOOP;
    send_run(&r);
    expect_nack(MSG_RUN, NACK_NO_CONTROLLER, "closed loop without CONTROL");
    send_control(32767, 32767, 15, 0, 65535, 65535);
    collect();
    const uint8_t ack[] = {MSG_ACK, MSG_CONTROL};
    expect_message(0, ack, 2, "CONTROL");
    send_run(&r);
    collect();
    const uint8_t ack_run[] = {MSG_ACK, MSG_RUN};
    expect_message(0, ack_run, 2, "closed loop after CONTROL");
    send_control(1, 1, 1, 0, 0, 0);
    expect_nack(MSG_CONTROL, NACK_BUSY, "CONTROL while running");
}

static void test_run_parameters(void)
{
    start_device(FAULT_NONE);
    run_t good = STEP_RUN;
    good.kind = EXCITATION_PRBS;
    good.order = 7;
    good.taps = 0x60;
    good.seed = 1;
    good.clock = 1;
    run_t bad[20];
    int nb = 0;
    for (int i = 0; i < 20; i++) {
        bad[i] = good;
    }
    bad[nb++].period = HAL_SAMPLE_PERIOD_MIN_US - 1;
    bad[nb++].period = HAL_SAMPLE_PERIOD_MAX_US + 1;
    bad[nb++].block = 0;
    bad[nb++].block = MAX_BLOCK + 1;
    bad[nb].channels = CHANNEL_CURRENT; /* 6-byte rows fit 38, but not beyond max_block */
    bad[nb++].block = 33;
    bad[nb].kind = 0;
    nb++;
    bad[nb++].kind = 6;
    bad[nb++].order = 17;
    bad[nb++].order = 1;
    bad[nb++].seed = 0;
    bad[nb++].clock = 0;
    bad[nb++].mode = 2;
    bad[nb++].channels = 0x04;              /* no such column */
    bad[nb++].channels = CHANNEL_SETPOINT;  /* open loop has no setpoint */
    bad[nb].kind = EXCITATION_SQUARE;
    bad[nb++].clock = 0;
    bad[nb].kind = EXCITATION_RAMP;
    bad[nb++].clock = 0;
    bad[nb].kind = EXCITATION_STREAM; /* a streamed excitation does not repeat */
    bad[nb++].repeat = 100;
    for (int i = 0; i < nb; i++) {
        send_run(&bad[i]);
        expect_nack(MSG_RUN, NACK_BAD_PARAMETER, "bad RUN");
        CHECK(fake_timer_period_us == DEVICE_IDLE_PERIOD_US, "bad RUN %d retimed", i);
    }
    /* 8-byte rows: 29 a block fit 250 bytes, 30 do not */
    send_control(100, 10, 4, 0, 0, 0);
    collect();
    run_t closed = good;
    closed.mode = MODE_CLOSED_LOOP;
    closed.channels = CHANNEL_CURRENT | CHANNEL_SETPOINT;
    closed.block = 30;
    send_run(&closed);
    expect_nack(MSG_RUN, NACK_BAD_PARAMETER, "30 rows of 8 bytes");
    closed.block = 29;
    send_run(&closed);
    collect();
    const uint8_t ack_run[] = {MSG_ACK, MSG_RUN};
    expect_message(0, ack_run, 2, "29 rows of 8 bytes");
    send_run(&closed);
    expect_nack(MSG_RUN, NACK_BUSY, "RUN while running");
    CHECK(fake_timer_period_us == 1000, "sample period %u", fake_timer_period_us);

    /* the port's whole period range, and a limit above its full scale clamped */
    uint16_t edges[] = {HAL_SAMPLE_PERIOD_MIN_US, HAL_SAMPLE_PERIOD_MAX_US};
    for (int i = 0; i < 2; i++) {
        start_device(FAULT_NONE);
        run_t r = STEP_RUN;
        r.period = edges[i];
        r.high = HAL_PWM_MAX + 100;
        r.limit = 0xFFFF;
        send_run(&r);
        collect();
        expect_message(0, ack_run, 2, "RUN at the edge of the period range");
        CHECK(fake_timer_period_us == edges[i], "period %u, expected %u", fake_timer_period_us,
              edges[i]);
        fake_tick();
        CHECK(fake_pwm == HAL_PWM_MAX, "duty %d, expected full scale %d", fake_pwm, HAL_PWM_MAX);
    }
}

/* ---- experiments ---------------------------------------------------------------------- */

/* Every row as the device defined it, on the pins at its tick, and zero after the last. */
static void check_open_loop_rows(const experiment_t *e, const run_t *r, const char *what)
{
    excitation_params_t p = params_of(r->kind, r->low, r->high, r->order, r->taps, r->seed,
                                      r->clock, r->delay, r->repeat);
    int limit = r->limit < HAL_PWM_MAX ? r->limit : HAL_PWM_MAX;
    int first_diff = -1;
    for (int k = 0; k < e->rows; k++) {
        int64_t v = reference_value(&p, k);
        int16_t want = (int16_t)(v > limit ? limit : (v < -limit ? -limit : v));
        if ((e->u[k] != want || e->pwm_at[k] != want) && first_diff < 0) {
            first_diff = k;
        }
    }
    CHECK(first_diff < 0, "%s: sample %d: u %d, pins %d", what, first_diff,
          first_diff >= 0 ? e->u[first_diff] : 0, first_diff >= 0 ? e->pwm_at[first_diff] : 0);
    CHECK(e->rows == (int)r->n, "%s: %d rows of %u", what, e->rows, r->n);
    CHECK(e->pwm_at[r->n] == 0 && fake_pwm == 0, "%s: output not zero after the experiment", what);
    CHECK(e->got_done && done_reason(e) == DONE_COMPLETE && done_n_samples(e) == r->n
              && done_n_blocks(e) == (r->n + r->block - 1) / r->block,
          "%s: DONE reason %u n %u blocks %u", what, done_reason(e), done_n_samples(e),
          done_n_blocks(e));
}

static void test_experiments(const prbs_case_t *prbs)
{
    /* step: delay, clamped to the limit, blocks of 32 and a shorter last one */
    start_device(FAULT_NONE);
    run_t step = {7, 1000, 100, 32, 150, 0, MODE_OPEN_LOOP, 0, EXCITATION_STEP, 0, 3, 0, 200, 0, 0, 0, 0, 0};
    run_experiment(&ex, &step, 120, encoder_ramp, NULL, NULL);
    check_open_loop_rows(&ex, &step, "step");
    CHECK(ex.blocks == 4, "%d blocks", ex.blocks);
    int ok = 1;
    for (int k = 0; k < 100; k++) {
        ok &= ex.dcount[k] == k % 7; /* counts gained over the period ending at tick k */
    }
    CHECK(ok, "step: dcount wrong");
    const uint8_t want_done[] = {MSG_DONE, 7, 0, 100, 0, 0, 0, 4, 0, 0, 0, 0, 0, 0, 0,
                                 0, 0, 0, 0, 0, 0, DONE_COMPLETE};
    CHECK(memcmp(ex.done, want_done, sizeof want_done) == 0, "DONE bytes");

    /* the PRBS of motorid.signals, one sample per block */
    if (prbs->n) {
        start_device(FAULT_NONE);
        run_t r = {8, 200, (uint32_t)prbs->n, 1, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_PRBS, 0,
                   (uint16_t)prbs->delay, (int16_t)prbs->low, (int16_t)prbs->high,
                   (uint8_t)prbs->order, (uint16_t)prbs->taps, (uint16_t)prbs->seed,
                   (uint16_t)prbs->clock, 0};
        run_experiment(&ex, &r, prbs->n + 10, encoder_ramp, NULL, NULL);
        CHECK(ex.blocks == prbs->n, "%d blocks for %d samples", ex.blocks, prbs->n);
        CHECK(ex.rows == prbs->n && memcmp(ex.u, prbs->u, sizeof(int16_t) * (size_t)prbs->n) == 0,
              "PRBS on the wire differs from motorid.signals");
    }

    /* square, ramp and repeat on the wire, against the definitions */
    const run_t shapes[] = {
        {9, 500, 700, 25, 800, 0, MODE_OPEN_LOOP, 0, EXCITATION_SQUARE, 0, 5, -300, 700, 0, 0, 0, 37, 0},
        {10, 500, 900, 30, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_RAMP, 0, 20, 900, -1000, 0, 0, 0, 333, 0},
        {11, 500, 900, 17, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_RAMP, 250, 7, -200, 999, 0, 0, 0, 101, 0},
        {12, 500, 800, 32, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_PRBS, 127, 2, -400, 400, 7, 0x60, 9, 2, 0},
        {13, 500, 400, 8, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_SQUARE, 30, 0, 10, 20, 0, 0, 0, 4, 0},
    };
    for (size_t i = 0; i < sizeof shapes / sizeof shapes[0]; i++) {
        start_device(FAULT_NONE);
        run_experiment(&ex, &shapes[i], (int)shapes[i].n + 10, encoder_ramp, NULL, NULL);
        check_open_loop_rows(&ex, &shapes[i], "shape");
    }
}

/* The current column: row k carries what the conversion of tick k sampled, complete one tick
 * later; with 6-byte rows the sample ring wraps at 252 bytes. */
static uint16_t current_wave(int tick)
{
    return (uint16_t)((tick * 37 + 11) % 4096);
}

static void test_current_column(void)
{
    start_device(FAULT_NONE);
    run_t r = {20, 1000, 500, 13, 1000, 0, MODE_OPEN_LOOP, CHANNEL_CURRENT, EXCITATION_STEP, 0, 0,
               0, 321, 0, 0, 0, 0, 0};
    run_experiment(&ex, &r, 520, encoder_ramp, current_wave, NULL);
    check_open_loop_rows(&ex, &r, "current");
    int bad = -1;
    for (int k = 0; k < ex.rows; k++) {
        if (ex.current[k] != ex.current_at[k] && bad < 0) {
            bad = k;
        }
    }
    CHECK(bad < 0, "row %d: current %u, sampled %u at its tick", bad, bad >= 0 ? ex.current[bad] : 0,
          bad >= 0 ? ex.current_at[bad] : 0);
    CHECK(fake_adc_reads == 0, "the port's result was read %u times by core", fake_adc_reads);

    /* STOP between ticks: the last row waits for the current of its conversion */
    start_device(FAULT_NONE);
    r.n = 5000;
    memset(&ex, 0, sizeof ex);
    send_run(&r);
    collect();
    for (int tick = 0; tick < 40; tick++) {
        fake_current = current_wave(tick);
        ex.current_at[tick] = fake_current;
        fake_tick();
        dev_poll();
        collect();
        take_messages(&ex, &r);
    }
    send1(MSG_STOP);
    collect();
    take_messages(&ex, &r);
    CHECK(ex.rows == 40 && ex.got_done && done_reason(&ex) == DONE_STOPPED && done_n_samples(&ex) == 40,
          "STOP: %d rows, DONE n %u", ex.rows, done_n_samples(&ex));
    CHECK(ex.current[39] == ex.current_at[39] && fake_adc_reads == 1, "the last row's current %u",
          ex.current[39]);
}

/* Closed loop: every row's duty is the loop's for its setpoint and dcount. */
static double motor_speed;
static int16_t motor_model(int tick, int16_t duty)
{
    (void)tick;
    motor_speed += (duty * 0.05 - motor_speed) * 0.1;
    return (int16_t)(motor_speed + 0.5);
}
static int16_t swapped_motor_model(int tick, int16_t duty)
{
    return (int16_t)-motor_model(tick, duty);
}

static void check_closed_loop_rows(const experiment_t *e, const speed_gains_t *g, int limit,
                                   const char *what)
{
    reference_loop_t ref = {0, 0, 0, false};
    int bad = -1;
    for (int k = 0; k < e->rows; k++) {
        int16_t u = reference_step(&ref, g, limit, e->setpoint[k], e->dcount[k]);
        if (ref.runaway) {
            u = 0; /* the sample that detects a runaway applies 0 */
        }
        if ((u != e->u[k] || e->pwm_at[k] != u) && bad < 0) {
            bad = k;
        }
    }
    CHECK(bad < 0, "%s: row %d: u %d, the loop's %d", what, bad, bad >= 0 ? e->u[bad] : 0, bad);
}

static void test_closed_loop(void)
{
    /* a step of the speed setpoint, 30 counts a period, on a motor */
    start_device(FAULT_NONE);
    speed_gains_t g = gains_of(900, 60, 6, 0, 0);
    send_control(g.kp, g.ki, g.shift, 0, 0, 0);
    collect();
    run_t r = {30, 1000, 800, 20, 700, 0, MODE_CLOSED_LOOP, CHANNEL_SETPOINT | CHANNEL_CURRENT,
               EXCITATION_STEP, 0, 10, 0, 16 * 30, 0, 0, 0, 0, 0};
    motor_speed = 0;
    run_experiment(&ex, &r, 820, motor_model, current_wave, NULL);
    CHECK(ex.rows == 800 && ex.got_done && done_reason(&ex) == DONE_COMPLETE, "closed: %d rows",
          ex.rows);
    bool ok = true;
    for (int k = 0; k < ex.rows; k++) {
        ok &= ex.setpoint[k] == (k < 10 ? 0 : 16 * 30);
    }
    CHECK(ok, "closed loop: setpoint column");
    check_closed_loop_rows(&ex, &g, 700, "closed step");
    int settled = 0;
    for (int k = 700; k < 800; k++) {
        settled += abs(ex.dcount[k] - 30) <= 1;
    }
    CHECK(settled > 90, "the loop did not settle: %d of 100 samples within 1 count", settled);

    /* a ramp of the setpoint, repeated, no setpoint column */
    start_device(FAULT_NONE);
    g = gains_of(500, 30, 5, 30, 100);
    send_control(g.kp, g.ki, g.shift, 0, 30, 100);
    collect();
    run_t ramp = {31, 500, 900, 32, 1000, 0, MODE_CLOSED_LOOP, CHANNEL_SETPOINT, EXCITATION_RAMP,
                  300, 0, -16 * 20, 16 * 25, 0, 0, 0, 150, 0};
    motor_speed = 0;
    run_experiment(&ex, &ramp, 920, motor_model, NULL, NULL);
    CHECK(ex.rows == 900 && done_reason(&ex) == DONE_COMPLETE, "closed ramp: %d rows", ex.rows);
    check_closed_loop_rows(&ex, &g, 1000, "closed ramp");

    /* runaway: the encoder reads the motor backwards; FAULT(RUNAWAY) within the run, the
     * output zeroed, DONE(FAULT), latched for the next HELLO */
    start_device(FAULT_NONE);
    g = gains_of(900, 60, 6, 25, 5);
    send_control(g.kp, g.ki, g.shift, 0, 25, 5);
    collect();
    run_t runaway = {32, 1000, 2000, 10, 400, 0, MODE_CLOSED_LOOP, CHANNEL_SETPOINT, EXCITATION_STEP,
                     0, 0, 0, 16 * 30, 0, 0, 0, 0, 0};
    motor_speed = 0;
    run_experiment(&ex, &runaway, 2000, swapped_motor_model, NULL, NULL);
    CHECK(ex.got_done && done_reason(&ex) == DONE_FAULT, "runaway: no DONE(FAULT)");
    /* the run of 25 saturated samples from sample 0: the 25th (24) trips; its row records
     * the 0 it applied, and it is the last */
    CHECK(ex.rows == 25 && done_n_samples(&ex) == 25, "runaway after %d samples", ex.rows);
    CHECK(ex.n_others >= 1 && ex.others[ex.n_others - 1].p[0] == MSG_FAULT
              && ex.others[ex.n_others - 1].p[1] == FAULT_RUNAWAY
              && u32_at(ex.others[ex.n_others - 1].p + 2) == (uint32_t)ex.rows * 1000u,
          "no FAULT(RUNAWAY) at the tick of sample %d", ex.rows - 1);
    CHECK(ex.u[ex.rows - 1] == 0 && ex.pwm_at[ex.rows - 1] == 0 && fake_pwm == 0,
          "runaway: output %d", ex.pwm_at[ex.rows - 1]);
    check_closed_loop_rows(&ex, &g, 400, "runaway");
    reference_loop_t ref = {0, 0, 0, false};
    for (int k = 0; k < ex.rows - 1; k++) {
        reference_step(&ref, &g, 400, ex.setpoint[k], ex.dcount[k]);
    }
    CHECK(!ref.runaway, "the loop saw a runaway before the last row");
    reference_step(&ref, &g, 400, ex.setpoint[ex.rows - 1], ex.dcount[ex.rows - 1]);
    CHECK(ref.runaway, "the loop saw no runaway at the last row");
    /* with the current column: the tripping row waits for its conversion, like any last row */
    start_device(FAULT_NONE);
    send_control(g.kp, g.ki, g.shift, 0, 25, 5);
    collect();
    runaway.channels = CHANNEL_SETPOINT | CHANNEL_CURRENT;
    motor_speed = 0;
    run_experiment(&ex, &runaway, 2000, swapped_motor_model, current_wave, NULL);
    int wrong = 0;
    for (int k = 0; k < ex.rows; k++) {
        wrong += ex.current[k] != ex.current_at[k];
    }
    CHECK(ex.rows == 25 && done_reason(&ex) == DONE_FAULT && wrong == 0 && ex.u[24] == 0,
          "runaway with the current: %d rows, %d currents wrong", ex.rows, wrong);
    const uint8_t hello[] = {MSG_HELLO, 2};
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 2 && messages[0].p[24] == FAULT_RUNAWAY && messages[1].p[1] == FAULT_RUNAWAY,
          "RUNAWAY not latched");
}

/* Continuous: n_samples 0 runs until STOP. */
static void test_continuous(void)
{
    start_device(FAULT_NONE);
    run_t r = {40, 200, 0, 32, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_PRBS, 600, 0, -100, 100, 9,
               0x110, 3, 2, 0};
    memset(&ex, 0, sizeof ex);
    send_run(&r);
    collect();
    for (int tick = 0; tick < 6000; tick++) {
        fake_encoder = (int16_t)(fake_encoder + encoder_ramp(tick, fake_pwm));
        fake_tick();
        ex.pwm_at[tick] = fake_pwm;
        dev_poll();
        if (tick % 10 == 0) {
            send1(MSG_HEARTBEAT);
        }
        collect();
        take_messages(&ex, &r);
    }
    CHECK(!ex.got_done && ex.rows == 5984, "continuous: %d rows before STOP", ex.rows);
    send1(MSG_STOP);
    collect();
    take_messages(&ex, &r);
    CHECK(ex.got_done && done_reason(&ex) == DONE_STOPPED && done_n_samples(&ex) == 6000
              && ex.rows == 6000, "continuous: DONE n %u, %d rows", done_n_samples(&ex), ex.rows);
    excitation_params_t p = params_of(r.kind, r.low, r.high, r.order, r.taps, r.seed, r.clock,
                                      r.delay, r.repeat);
    int bad = -1;
    for (int k = 0; k < ex.rows; k++) {
        if (ex.u[k] != reference_value(&p, k) && bad < 0) {
            bad = k;
        }
    }
    CHECK(bad < 0, "continuous repeated PRBS differs at %d", bad);
}

/* STREAM: the host's values, an underrun, late and early values. */
static const run_t *stream_run;
static int stream_sent;
static int stream_pause_from, stream_pause_to;
static int16_t stream_value(int k) { return (int16_t)(((k * 13) % 401) - 200); }
static void stream_feed(int tick)
{
    /* keep 40 ahead of the tick, in messages of 20; nothing sent in the pause */
    if (tick >= stream_pause_from && tick < stream_pause_to) {
        return;
    }
    while (stream_sent < tick + 40 && stream_sent < (int)stream_run->n + 20) {
        int16_t v[20];
        for (int i = 0; i < 20; i++) {
            v[i] = stream_value(stream_sent + i);
        }
        send_setpoints(stream_run->id, (uint32_t)stream_sent, v, 20);
        stream_sent += 20;
    }
}

static void test_stream(void)
{
    start_device(FAULT_NONE);
    run_t r = {50, 1000, 600, 16, 150, 0, MODE_OPEN_LOOP, 0, EXCITATION_STREAM, 0, 0, 0, 0, 0, 0, 0,
               0, -37};
    stream_run = &r;
    stream_sent = 0;
    /* the host falls silent (as for SETPOINTS) from tick 200 to 300: samples it had not sent
     * by then underrun */
    stream_pause_from = 200;
    stream_pause_to = 300;
    run_experiment(&ex, &r, 620, encoder_ramp, NULL, stream_feed);
    CHECK(ex.rows == 600 && done_reason(&ex) == DONE_COMPLETE, "stream: %d rows", ex.rows);
    int under = 0, bad = -1;
    for (int k = 0; k < ex.rows; k++) {
        bool was_sent = k < 240 || k >= 300; /* 40 ahead at tick 199, then resumed at 300 */
        int16_t v = stream_value(k);
        int16_t want = was_sent ? (int16_t)(v > 150 ? 150 : (v < -150 ? -150 : v)) : -37;
        under += !was_sent;
        if ((ex.u[k] != want || ex.pwm_at[k] != want) && bad < 0) {
            bad = k;
        }
    }
    CHECK(bad < 0, "stream: sample %d: u %d", bad, bad >= 0 ? ex.u[bad] : 0);
    CHECK(done_underruns(&ex) == under && under == 60, "stream: DONE underruns %u, expected %d",
          done_underruns(&ex), under);
    CHECK(ex.last_underruns == under, "the last SAMPLES header's underruns %u", ex.last_underruns);
    /* no NACK: every message was in the window */
    CHECK(ex.n_others == 0, "stream: %d other messages (type 0x%02x)", ex.n_others,
          ex.n_others ? ex.others[0].p[0] : 0);

    /* the SAMPLES headers count the underruns up to their block's end: a block by block run */
    start_device(FAULT_NONE);
    r.n = 200;
    r.block = 10;
    memset(&ex, 0, sizeof ex);
    send_run(&r);
    collect();
    int16_t v[64];
    for (int i = 0; i < 64; i++) {
        v[i] = (int16_t)i;
    }
    send_setpoints(r.id, 0, v, 15); /* 0 .. 14 */
    send_setpoints(r.id, 18, v, 10); /* 18 .. 27 */
    uint16_t headers[20];
    int nh = 0;
    for (int tick = 0; tick < 60; tick++) {
        fake_tick();
        dev_poll();
        send1(MSG_HEARTBEAT);
        collect();
        for (int i = 0; i < n_messages; i++) {
            if (messages[i].p[0] == MSG_SAMPLES && nh < 20) {
                headers[nh++] = u16_at(messages[i].p + 15);
            }
            if (messages[i].p[0] == MSG_HEARTBEAT && tick == 5) {
                /* stream level: 15 + 10 sent, 6 taken, 19 buffered */
                CHECK(u16_at(messages[i].p + 6) == 19 && u16_at(messages[i].p + 8) == 0,
                      "HEARTBEAT stream_level %u underruns %u", u16_at(messages[i].p + 6),
                      u16_at(messages[i].p + 8));
            }
        }
    }
    /* blocks: 0..9 none, 10..19 three (15, 16, 17), 20..29 two (28, 29), then all */
    CHECK(nh >= 5 && headers[0] == 0 && headers[1] == 3 && headers[2] == 5 && headers[3] == 15
              && headers[4] == 25, "underruns in the headers: %u %u %u %u %u", headers[0],
          headers[1], headers[2], headers[3], headers[4]);

    /* late, too early, another experiment's */
    start_device(FAULT_NONE);
    r.n = 1000;
    send_run(&r);
    collect();
    for (int tick = 0; tick < 10; tick++) {
        fake_tick();
        dev_poll();
    }
    collect();
    send_setpoints(r.id, 0, v, 5); /* all five applied already: dropped silently */
    collect();
    CHECK(n_messages == 0, "late SETPOINTS answered (%d)", n_messages);
    send_setpoints(r.id, 60, v, 14); /* 60 .. 73: 10 + 64 = 74 is the first beyond */
    collect();
    CHECK(n_messages == 0, "SETPOINTS within the window answered");
    send_setpoints(r.id, 70, v, 20); /* 70 .. 89: some beyond the window: one NACK */
    expect_nack(MSG_SETPOINTS, NACK_BUFFER_FULL, "beyond the window");
    send_setpoints((uint16_t)(r.id + 1), 20, v, 3);
    expect_nack(MSG_SETPOINTS, NACK_BAD_PARAMETER, "another experiment's SETPOINTS");
    /* a SETPOINTS whose CRC fails stages nothing that is ever applied */
    uint8_t p[8 + 2 * 4] = {MSG_SETPOINTS};
    put16(p + 1, r.id);
    put32(p + 3, 12);
    p[7] = 4;
    for (int i = 0; i < 4; i++) {
        put16(p + 8 + 2 * i, 999);
    }
    uint8_t frame[64];
    size_t nf = encode_frame(p, sizeof p, frame, CRC16_INIT_V2);
    frame[nf - 3] ^= 0x40; /* in the CRC */
    for (size_t i = 0; i < nf; i++) {
        dev_rx_byte(frame[i]);
    }
    expect_nack(0, NACK_BAD_CRC, "corrupt SETPOINTS");
    memset(&ex, 0, sizeof ex);
    for (int tick = 10; tick < 100; tick++) {
        fake_tick();
        ex.pwm_at[tick] = fake_pwm;
        dev_poll();
        send1(MSG_HEARTBEAT);
    }
    collect();
    bool ok = true;
    for (int tick = 10; tick < 100; tick++) {
        int16_t want = tick >= 60 && tick <= 73 ? (int16_t)(tick - 60) : -37;
        ok &= ex.pwm_at[tick] == want;
    }
    CHECK(ok, "stream: a late, an early or a corrupt value was applied");

    /* STREAM with a delay: zeros during it, whatever the host sends for those samples */
    start_device(FAULT_NONE);
    r.n = 100;
    r.delay = 30;
    r.block = 25;
    stream_sent = 0;
    stream_pause_from = stream_pause_to = -1;
    run_experiment(&ex, &r, 120, encoder_ramp, NULL, stream_feed);
    ok = ex.rows == 100;
    for (int k = 0; k < ex.rows; k++) {
        int16_t v2 = stream_value(k);
        ok &= ex.u[k] == (k < 30 ? 0 : (int16_t)(v2 > 150 ? 150 : (v2 < -150 ? -150 : v2)));
    }
    CHECK(ok && done_underruns(&ex) == 0, "stream with a delay (underruns %u)", done_underruns(&ex));

    /* closed loop streamed: an underrun bypasses the loop (I held), setpoint column 0 */
    start_device(FAULT_NONE);
    speed_gains_t g = gains_of(700, 40, 6, 0, 0);
    send_control(g.kp, g.ki, g.shift, 0, 0, 0);
    collect();
    run_t cl = {51, 1000, 500, 20, 500, 0, MODE_CLOSED_LOOP, CHANNEL_SETPOINT, EXCITATION_STREAM, 0,
                0, 0, 0, 0, 0, 0, 0, 25};
    stream_run = &cl;
    stream_sent = 0;
    stream_pause_from = 150;
    stream_pause_to = 230;
    motor_speed = 0;
    run_experiment(&ex, &cl, 520, motor_model, NULL, stream_feed);
    /* sent 40 ahead in 20s: up to 199 before the pause, again from 230 */
    CHECK(ex.rows == 500 && done_underruns(&ex) == 30, "closed stream: %d rows, %u underruns",
          ex.rows, done_underruns(&ex));
    reference_loop_t ref = {0, 0, 0, false};
    bad = -1;
    for (int k = 0; k < ex.rows; k++) {
        bool under_k = k >= 200 && k < 230;
        int16_t u;
        if (under_k) {
            u = 25;
            ref.run = 0;
            ok = ex.setpoint[k] == 0;
        } else {
            u = reference_step(&ref, &g, 500, stream_value(k), ex.dcount[k]);
            ok = ex.setpoint[k] == stream_value(k);
        }
        if ((!ok || ex.u[k] != u) && bad < 0) {
            bad = k;
        }
    }
    CHECK(bad < 0, "closed stream: row %d", bad);
}

static void test_stop_and_host_timeout(void)
{
    const uint8_t hello[] = {MSG_HELLO, 2};
    run_t step = {3, 1000, 1000, 10, 1000, 50, MODE_OPEN_LOOP, 0, EXCITATION_STEP, 0, 0, 0, 100, 0,
                  0, 0, 0, 0};

    /* STOP: DONE(STOPPED) after the samples so far, then ACK */
    start_device(FAULT_NONE);
    send_run(&step);
    for (int i = 0; i < 25; i++) {
        fake_tick();
        dev_poll();
    }
    send1(MSG_STOP);
    collect();
    CHECK(fake_pwm == 0, "STOP left duty %d", fake_pwm);
    int s = n_messages;
    CHECK(s >= 5 && messages[s - 2].p[0] == MSG_DONE && messages[s - 2].p[21] == DONE_STOPPED
              && u32_at(messages[s - 2].p + 3) == 25 && u32_at(messages[s - 2].p + 7) == 3,
          "no DONE(STOPPED, 25 samples, 3 blocks)");
    CHECK(messages[s - 1].p[0] == MSG_ACK && messages[s - 1].p[1] == MSG_STOP, "no ACK(STOP)");
    CHECK(fake_timer_period_us == DEVICE_IDLE_PERIOD_US, "not back to the idle tick");

    /* host silence for 50 ms: output zero, FAULT, DONE(FAULT); HELLO reports it */
    start_device(FAULT_NONE);
    send_run(&step);
    int tick;
    for (tick = 1; tick <= 100; tick++) {
        fake_tick();
        dev_poll();
        if (fake_pwm == 0) {
            break;
        }
    }
    CHECK(tick == 50, "output zeroed at tick %d, expected 50", tick);
    collect();
    s = n_messages;
    CHECK(s >= 3 && messages[s - 2].p[0] == MSG_FAULT && messages[s - 2].p[1] == FAULT_HOST_TIMEOUT
              && u32_at(messages[s - 2].p + 2) == 50000u, "no FAULT(HOST_TIMEOUT) at 50 ms");
    CHECK(messages[s - 1].p[0] == MSG_DONE && messages[s - 1].p[21] == DONE_FAULT, "no DONE(FAULT)");
    send1(MSG_HEARTBEAT);
    collect();
    CHECK(n_messages == 1 && messages[0].p[5] == STATE_FAULT, "HEARTBEAT state not FAULT");
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 2 && messages[0].p[24] == FAULT_HOST_TIMEOUT && messages[1].p[0] == MSG_FAULT,
          "HELLO did not report the host timeout");

    /* SETPOINTS feed the watchdog like any frame */
    start_device(FAULT_NONE);
    step.kind = EXCITATION_STREAM;
    send_run(&step);
    int16_t v[1] = {5};
    for (tick = 0; tick < 300; tick++) {
        fake_tick();
        dev_poll();
        if (tick % 40 == 0) {
            send_setpoints(step.id, (uint32_t)tick + 1, v, 1);
        }
    }
    CHECK(dev_tick_state.phase == PHASE_SAMPLING, "SETPOINTS did not feed the watchdog");
    collect();

    /* HELLO while running stops the experiment first */
    start_device(FAULT_NONE);
    step.kind = EXCITATION_STEP;
    send_run(&step);
    fake_tick();
    host_send(hello, sizeof hello);
    collect();
    s = n_messages;
    CHECK(s >= 2 && messages[s - 2].p[0] == MSG_DONE && messages[s - 2].p[21] == DONE_STOPPED
              && messages[s - 1].p[0] == MSG_INFO, "HELLO while running");
}

static void test_tx_overflow_and_overrun(void)
{
    /* the UART sends nothing while the experiment runs: blocks are dropped and counted */
    start_device(FAULT_NONE);
    run_t step = {9, 200, 640, 32, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_STEP, 0, 0, 0, 10, 0, 0,
                  0, 0, 0};
    send_run(&step);
    collect();
    /* host_timeout_ms 1000: no heartbeat needed in 128 ms. The ticks that fire while core
     * waits for the stalled UART count too (fake_adc_starts): the run ends only after the
     * stall, whose end waits for the UART */
    unsigned ticks0 = fake_adc_starts;
    fake_uart_stalled = true;
    while (fake_adc_starts - ticks0 < 560u) {
        fake_tick();
        dev_poll();
    }
    fake_uart_stalled = false;
    while (fake_adc_starts - ticks0 < 642u) {
        fake_tick();
        dev_poll();
    }
    collect();
    memset(&ex, 0, sizeof ex);
    int samples = 0, received = 0;
    for (int i = 0; i < n_messages; i++) {
        if (messages[i].p[0] == MSG_SAMPLES) {
            samples += messages[i].p[13];
            received++;
            CHECK(u32_at(messages[i].p + 9) == 32u * u16_at(messages[i].p + 3), "k0 of a block");
        } else if (messages[i].p[0] == MSG_DONE) {
            memcpy(ex.done, messages[i].p, sizeof ex.done);
        }
    }
    CHECK(done_n_blocks(&ex) == 20 && done_tx_dropped(&ex) > 0
              && received + done_tx_dropped(&ex) == 20, "blocks %u, received %d, dropped %u",
          done_n_blocks(&ex), received, done_tx_dropped(&ex));
    CHECK(samples == 32 * received && done_n_samples(&ex) == 640, "samples %d", samples);

    /* 8-byte rows in blocks of 28 leave the ring of 31 rows two to spare: a block that
     * finds a reply still on its way out waits for it (a tick or two) rather than being
     * dropped */
    start_device(FAULT_NONE);
    send_control(64, 8, 6, 0, 0, 0);
    collect();
    run_t big = {12, 200, 280, 28, 200, 0, MODE_CLOSED_LOOP, CHANNEL_CURRENT | CHANNEL_SETPOINT,
                 EXCITATION_STEP, 0, 0, 0, 100, 0, 0, 0, 0, 0};
    memset(&ex, 0, sizeof ex);
    send_run(&big);
    collect();
    for (int tick = 0; tick < 300; tick++) {
        fake_tick();
        if (tick % 28 == 27) {
            send1(MSG_HEARTBEAT); /* its reply is in the transmit ring as the block completes */
            dev_poll();
            continue;             /* and the UART sends it only by the next tick */
        }
        dev_poll();
        collect();
        take_messages(&ex, &big);
    }
    CHECK(ex.got_done && done_tx_dropped(&ex) == 0 && ex.rows == 280 && done_overruns(&ex) == 0,
          "28 rows of 8 bytes behind a reply: %u dropped, %d rows, %u overruns",
          done_tx_dropped(&ex), ex.rows, done_overruns(&ex));

    /* the main loop stalls for a full sample ring: stop, FAULT(OVERRUN), DONE(FAULT) */
    const uint8_t rows[] = {4, 6, 8};
    for (int i = 0; i < 3; i++) {
        start_device(FAULT_NONE);
        send_control(1, 1, 1, 0, 0, 0);
        run_t r = step;
        r.channels = rows[i] == 4 ? 0 : (rows[i] == 6 ? CHANNEL_CURRENT : CHANNEL_CURRENT | CHANNEL_SETPOINT);
        r.mode = rows[i] == 8 ? MODE_CLOSED_LOOP : MODE_OPEN_LOOP;
        r.block = 8;
        send_run(&r);
        unsigned capacity = SAMPLE_RING_BYTES / rows[i] - 1u; /* 63, 41, 31 */
        /* the ring of generated values (64 ahead) lasts longer than the sample ring */
        for (unsigned tick = 0; tick < capacity + 1 + (rows[i] != 4); tick++) {
            fake_tick();
        }
        CHECK(fake_pwm == 0, "overrun left duty %d", fake_pwm);
        dev_poll();
        collect();
        int s = n_messages;
        CHECK(s >= 2 && messages[s - 2].p[0] == MSG_FAULT && messages[s - 2].p[1] == FAULT_OVERRUN,
              "%u-byte rows: no FAULT(OVERRUN)", rows[i]);
        CHECK(messages[s - 1].p[0] == MSG_DONE && u16_at(messages[s - 1].p + 11) == 1
                  && u32_at(messages[s - 1].p + 3) == capacity
                  && messages[s - 1].p[21] == DONE_FAULT, "%u-byte rows: DONE after overrun: n %u",
              rows[i], u32_at(messages[s - 1].p + 3));
    }
}

/* The port's receive-overflow and quadrature-error counters, per experiment, in DONE. */
static void test_experiment_counters(void)
{
    run_t step = {5, 1000, 40, 8, 1000, 0, MODE_OPEN_LOOP, 0, EXCITATION_STEP, 0, 0, 0, 50, 0, 0, 0,
                  0, 0};

    /* counted from RUN on, across the 16-bit wrap of the port's counters */
    start_device(FAULT_NONE);
    fake_rx_overflows = 65530;
    fake_quadrature_errors = 65534;
    send_run(&step);
    collect();
    memset(&ex, 0, sizeof ex);
    for (int tick = 0; tick < 43; tick++) {
        if (tick == 5 || tick == 20 || tick == 39) {
            fake_quadrature_errors++; /* the encoder interrupt missed a step */
        }
        if (tick == 10) {
            fake_rx_overflows = (uint16_t)(fake_rx_overflows + 10u); /* a burst the port lost */
        }
        fake_tick();
        dev_poll();
        send1(MSG_HEARTBEAT);
        collect();
        take_messages(&ex, &step);
        if (tick == 41) {
            fake_quadrature_errors++; /* after the experiment: not its own */
            fake_rx_overflows++;
        }
    }
    CHECK(ex.got_done && done_quadrature(&ex) == 3, "quadrature errors %u, expected 3",
          done_quadrature(&ex));
    CHECK(done_rx_overflows(&ex) == 10, "rx overflows %u, expected 10", done_rx_overflows(&ex));
    CHECK(done_overruns(&ex) == 0 && done_underruns(&ex) == 0 && done_tx_dropped(&ex) == 0,
          "DONE counters");

    /* the next RUN starts from zero; STOP ends it with its own counts */
    send_run(&step);
    collect();
    fake_tick();
    fake_quadrature_errors = (uint16_t)(fake_quadrature_errors + 7u);
    fake_rx_overflows = (uint16_t)(fake_rx_overflows + 2u);
    fake_tick();
    dev_poll();
    send1(MSG_STOP);
    collect();
    memset(&ex, 0, sizeof ex);
    take_messages(&ex, &step);
    CHECK(ex.got_done && done_quadrature(&ex) == 7 && done_rx_overflows(&ex) == 2,
          "after STOP: quadrature %u, rx %u", done_quadrature(&ex), done_rx_overflows(&ex));
}

/* ---- the wire vectors of tests/vectors/frames-v2.txt ---------------------------------------- */

typedef struct {
    char name[48];
    uint8_t p[256];
    uint8_t len;
} vector_t;
static vector_t vectors[80];
static int n_vectors;

static const vector_t *vector(const char *name)
{
    for (int i = 0; i < n_vectors; i++) {
        if (strcmp(vectors[i].name, name) == 0) {
            return &vectors[i];
        }
    }
    CHECK(0, "no vector %s in frames-v2.txt", name);
    static const vector_t none = {"", {0}, 1};
    return &none;
}

static void send_vector(const char *name)
{
    const vector_t *v = vector(name);
    host_send(v->p, v->len);
}

static void expect_vector(int i, const char *name)
{
    const vector_t *v = vector(name);
    expect_message(i, v->p, v->len, name);
}

/* The host's messages of the vectors, sent to the device, and the device's answers against
 * the device's messages of the vectors, byte for byte where the device's state is the
 * vector's (the INFO's figures are a chip's, so only its layout is compared). */
static void test_wire_vectors(const char *path)
{
    FILE *f = open_or_die(path);
    char line[1200], hex[1100];
    n_vectors = 0;
    while (fgets(line, sizeof line, f) && n_vectors < (int)(sizeof vectors / sizeof vectors[0])) {
        vector_t *v = &vectors[n_vectors];
        if (line[0] == '#' || sscanf(line, "%47s %1099s", v->name, hex) != 2) {
            continue;
        }
        v->len = (uint8_t)hex_decode(hex, v->p, sizeof v->p);
        n_vectors++;
    }
    fclose(f);

    start_device(FAULT_NONE);
    send_vector("hello");
    collect();
    const vector_t *info = vector("info");
    CHECK(n_messages == 1 && messages[0].len == info->len && memcmp(messages[0].p, info->p, 2) == 0,
          "INFO against the vector's layout: %u bytes", messages[0].len);
    send_vector("heartbeat_host");
    collect();
    const vector_t *hb = vector("heartbeat_device");
    CHECK(n_messages == 1 && messages[0].len == hb->len && messages[0].p[0] == hb->p[0]
              && messages[0].p[5] == STATE_IDLE, "HEARTBEAT against the vector's layout");

    /* every RUN of the vectors is accepted (closed loop after the CONTROL vector), and STOP
     * ends it with DONE(STOPPED) and ACK(STOP) */
    static const char *const runs[] = {"run_step", "run_prbs", "run_prbs16_zero_bytes",
                                       "run_square_current", "run_ramp_repeat",
                                       "run_continuous_prbs", "run_stream",
                                       "run_stream_underrun_duty", "run_closed_loop_step",
                                       "run_closed_loop_stream"};
    for (size_t i = 0; i < sizeof runs / sizeof runs[0]; i++) {
        start_device(FAULT_NONE);
        const vector_t *run = vector(runs[i]);
        if (run->p[16] == MODE_CLOSED_LOOP) {
            send_vector(run->name);
            collect();
            expect_vector(0, "nack_no_controller");
            send_vector("control");
            collect();
            expect_vector(0, "ack_control");
        }
        send_vector(run->name);
        collect();
        if (run->p[11] > MAX_BLOCK) { /* more rows a block than this device's max_block */
            const uint8_t nack[] = {MSG_NACK, MSG_RUN, NACK_BAD_PARAMETER};
            expect_message(0, nack, 3, run->name);
            continue;
        }
        expect_vector(0, "ack_run");
        fake_tick();
        fake_tick();
        dev_poll();
        send_vector("stop");
        collect();
        CHECK(n_messages >= 2 && messages[n_messages - 2].p[0] == MSG_DONE
                  && messages[n_messages - 2].p[1 + BODY_DONE - 1] == DONE_STOPPED
                  && messages[n_messages - 1].p[0] == MSG_ACK
                  && messages[n_messages - 1].p[1] == MSG_STOP, "%s: STOP", run->name);
    }

    /* run_step to its end: DONE is the vector's (500 samples, 25 blocks, nothing lost) */
    start_device(FAULT_NONE);
    send_vector("run_step");
    collect();
    expect_vector(0, "ack_run");
    int blocks = 0;
    bool done = false;
    for (int tick = 0; tick < 600 && !done; tick++) {
        fake_tick();
        dev_poll();
        if (tick % 50 == 0) {
            send_vector("heartbeat_host");
        }
        collect();
        for (int i = 0; i < n_messages; i++) {
            blocks += messages[i].p[0] == MSG_SAMPLES;
            if (messages[i].p[0] == MSG_DONE) {
                expect_vector(i, "done");
                done = true;
            }
        }
    }
    CHECK(done && blocks == 25, "run_step: %d blocks, DONE %d", blocks, done);

    /* bad CRC, unknown type */
    const uint8_t bad_stop[] = {0x04, 0x04, 0x74, 0x5e, 0x00}; /* framing-v2-rejects.txt */
    for (size_t i = 0; i < sizeof bad_stop; i++) {
        dev_rx_byte(bad_stop[i]);
    }
    collect();
    expect_vector(0, "nack_bad_crc");
    const uint8_t unknown[] = {0x1F, 0x02};
    host_send(unknown, 1);
    collect();
    expect_vector(0, "nack_unknown");

    /* run_stream (experiment 9, continuous, delay 50, current column): the SETPOINTS
     * vectors for samples 50 and 82..113 are stored once sample 50 is next; setpoints_100
     * (experiment 256) is refused */
    start_device(FAULT_NONE);
    send_vector("run_stream");
    collect();
    expect_vector(0, "ack_run");
    memset(&ex, 0, sizeof ex);
    run_t stream = {9, 1000, 0, 20, 200, 500, MODE_OPEN_LOOP, CHANNEL_CURRENT, EXCITATION_STREAM,
                    0, 50, 0, 0, 0, 0, 0, 0, 0};
    for (int tick = 0; tick < 50; tick++) {
        fake_tick();
        dev_poll();
        collect();
        take_messages(&ex, &stream);
    }
    send_vector("setpoints_1");
    send_vector("setpoints_32");
    collect();
    take_messages(&ex, &stream);
    CHECK(ex.n_others == 0, "SETPOINTS vectors answered (%d messages)", ex.n_others);
    send_vector("setpoints_100");
    collect();
    take_messages(&ex, &stream);
    CHECK(ex.n_others == 1 && ex.others[0].len == 3 && ex.others[0].p[0] == MSG_NACK
              && ex.others[0].p[1] == MSG_SETPOINTS && ex.others[0].p[2] == NACK_BAD_PARAMETER,
          "setpoints_100 for another experiment");
    for (int tick = 50; tick < 140; tick++) {
        fake_tick();
        dev_poll();
        if (tick % 10 == 0) {
            send_vector("heartbeat_host");
        }
        collect();
        take_messages(&ex, &stream);
    }
    CHECK(ex.rows >= 120 && ex.u[50] == 0, "rows %d", ex.rows);
    int wrong = 0;
    for (int k = 82; k < 114 && k < ex.rows; k++) {
        int want = (k - 82) * 10 - 160;
        wrong += ex.u[k] != want;
    }
    CHECK(wrong == 0, "%d streamed duties differ from setpoints_32", wrong);
    CHECK(ex.last_underruns == (uint16_t)(31 + (ex.rows - 114)), "underruns %u for %d rows",
          ex.last_underruns, ex.rows);
    send_vector("stop");
    collect();
    send_vector("heartbeat_host"); /* idle again: no stream level, no underruns */
    collect();
    CHECK(n_messages == 1 && messages[0].p[5] == STATE_IDLE && u16_at(messages[0].p + 6) == 0
              && u16_at(messages[0].p + 8) == 0, "HEARTBEAT after the stream: level %u, "
          "underruns %u", u16_at(messages[0].p + 6), u16_at(messages[0].p + 8));
    printf("wire vectors: %d\n", n_vectors);
}

void test_device(const prbs_case_t *prbs, const char *frames_v2)
{
    test_wire_vectors(frames_v2);
    test_hello_info();
    test_bad_frames();
    test_control();
    test_run_parameters();
    test_experiments(prbs);
    test_current_column();
    test_closed_loop();
    test_continuous();
    test_stream();
    test_stop_and_host_timeout();
    test_tx_overflow_and_overrun();
    test_experiment_counters();
    printf("device tests done\n");
}
