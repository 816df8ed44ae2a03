/* Host unit tests of firmware/core: protocol vectors, CRC, PRBS against motorid.signals,
 * and the device state machine on a fake chip. Run by `make test`. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/crc16.h"
#include "../core/device.h"
#include "../core/excitation.h"
#include "../core/frame.h"
#include "../core/protocol.h"
#include "fake_hal.h"
#include "hal_port.h"

static int failures;
static int checks;

#define CHECK(cond, ...)                                                   \
    do {                                                                   \
        checks++;                                                          \
        if (!(cond)) {                                                     \
            failures++;                                                    \
            fprintf(stderr, "%s:%d: check failed: %s: ", __FILE__, __LINE__, #cond); \
            fprintf(stderr, __VA_ARGS__);                                  \
            fprintf(stderr, "\n");                                         \
        }                                                                  \
    } while (0)

static size_t hex_decode(const char *hex, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (strcmp(hex, "-") == 0) {
        return 0;
    }
    for (; hex[0] && hex[1] && n < cap; hex += 2) {
        unsigned v;
        sscanf(hex, "%2x", &v);
        out[n++] = (uint8_t)v;
    }
    return n;
}

static FILE *open_or_die(const char *path)
{
    FILE *f = fopen(path, "r");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(2);
    }
    return f;
}

/* ---- framing against tests/vectors --------------------------------------------------- */

static size_t encode_frame(const uint8_t *payload, size_t n, uint8_t *out)
{
    static tx_ring_t ring;
    ring.head = ring.tail = 0;
    frame_writer_t w;
    frame_begin(&w, &ring);
    for (size_t i = 0; i < n; i++) {
        frame_put(&w, payload[i]);
    }
    if (!frame_end(&w)) {
        return 0;
    }
    size_t len = tx_ring_used(&ring);
    for (size_t i = 0; i < len; i++) {
        out[i] = ring.data[(uint8_t)(ring.tail + i)];
    }
    return len;
}

static void test_frame_vectors(const char *path)
{
    FILE *f = open_or_die(path);
    char line[4096], name[64], payload_hex[1024], frame_hex[1024];
    int vectors = 0;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#' || sscanf(line, "%63s %1023s %1023s", name, payload_hex, frame_hex) != 3) {
            continue;
        }
        uint8_t payload[300], frame[300], encoded[300];
        size_t np = hex_decode(payload_hex, payload, sizeof payload);
        size_t nf = hex_decode(frame_hex, frame, sizeof frame);
        size_t ne = encode_frame(payload, np, encoded);
        CHECK(ne == nf && memcmp(encoded, frame, nf) == 0, "vector %s: encoder differs", name);

        /* the receiver accepts the frame; only host-sized frames fit its buffer */
        frame_reader_t r;
        frame_reader_init(&r);
        frame_status_t st = FRAME_PENDING;
        for (size_t i = 0; i < nf; i++) {
            st = frame_read_byte(&r, frame[i]);
        }
        if (nf - 1 <= RX_FRAME_MAX) {
            CHECK(st == FRAME_OK && r.len == np && memcmp(r.buf, payload, np) == 0,
                  "vector %s: decoder status %d len %u", name, st, r.len);
            /* one flipped bit: rejected (bad CRC or bad COBS), then resynchronised */
            frame[nf / 2] ^= 0x10;
            for (size_t i = 0; i < nf; i++) {
                st = frame_read_byte(&r, frame[i]);
            }
            CHECK(st == FRAME_BAD_CRC || st == FRAME_BAD_COBS, "vector %s: corrupt frame status %d",
                  name, st);
            frame[nf / 2] ^= 0x10;
            for (size_t i = 0; i < nf; i++) {
                st = frame_read_byte(&r, frame[i]);
            }
            CHECK(st == FRAME_OK && r.len == np, "vector %s: no resync after corruption", name);
        } else {
            CHECK(st == FRAME_TOO_LONG, "vector %s: long frame status %d", name, st);
        }
        vectors++;
    }
    fclose(f);
    CHECK(vectors >= 18, "only %d frame vectors read from %s", vectors, path);
    printf("frame vectors: %d\n", vectors);
}

static void test_crc_vectors(const char *path)
{
    FILE *f = open_or_die(path);
    char line[4096], data_hex[1024];
    unsigned expected;
    int vectors = 0;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#' || sscanf(line, "%1023s %x", data_hex, &expected) != 2) {
            continue;
        }
        uint8_t data[600];
        size_t n = hex_decode(data_hex, data, sizeof data);
        uint16_t crc = crc16_xmodem(data, n);
        CHECK(crc == expected, "crc of %.16s...: 0x%04x, expected 0x%04x", data_hex, crc, expected);
        vectors++;
    }
    fclose(f);
    CHECK(vectors >= 5, "only %d crc vectors read from %s", vectors, path);
    printf("crc vectors: %d\n", vectors);
}

/* ---- excitation against motorid.signals ---------------------------------------------- */

typedef struct {
    char kind[8];
    int order, taps, seed, clock, delay, low, high, n;
    int16_t u[20000];
} excitation_case_t;

static excitation_case_t first_prbs;

static int read_case(FILE *f, excitation_case_t *c)
{
    if (fscanf(f, "%7s %d %d %d %d %d %d %d %d", c->kind, &c->order, &c->taps, &c->seed,
               &c->clock, &c->delay, &c->low, &c->high, &c->n) != 9) {
        return 0;
    }
    for (int i = 0; i < c->n; i++) {
        int v;
        if (fscanf(f, "%d", &v) != 1) {
            return 0;
        }
        c->u[i] = (int16_t)v;
    }
    return 1;
}

static excitation_t excitation_of(const excitation_case_t *c, int16_t limit)
{
    excitation_t e;
    memset(&e, 0, sizeof e);
    e.kind = strcmp(c->kind, "prbs") == 0 ? EXCITATION_PRBS : EXCITATION_STEP;
    e.delay = (uint16_t)c->delay;
    e.level = (int16_t)c->high;
    e.taps = (uint16_t)c->taps;
    e.state = (uint16_t)c->seed;
    e.clock_period = (uint16_t)c->clock;
    e.low = (int16_t)c->low;
    e.high = (int16_t)c->high;
    e.limit = limit;
    return e;
}

static void test_excitation(const char *path)
{
    FILE *f = open_or_die(path);
    static excitation_case_t c;
    int cases = 0;
    while (read_case(f, &c)) {
        excitation_t e = excitation_of(&c, HAL_PWM_MAX);
        int first_diff = -1;
        for (int k = 0; k < c.n; k++) {
            int16_t u = excitation_next(&e);
            if (u != c.u[k] && first_diff < 0) {
                first_diff = k;
            }
        }
        CHECK(first_diff < 0, "%s order %d seed %d: differs from motorid.signals at sample %d",
              c.kind, c.order, c.seed, first_diff);
        /* clamped to the device limit, sample by sample */
        e = excitation_of(&c, 60);
        int clamp_ok = 1;
        for (int k = 0; k < c.n; k++) {
            int16_t want = c.u[k] > 60 ? 60 : (c.u[k] < -60 ? -60 : c.u[k]);
            clamp_ok &= excitation_next(&e) == want;
        }
        CHECK(clamp_ok, "%s order %d: not clamped to +-60", c.kind, c.order);
        if (cases == 0) {
            first_prbs = c;
        }
        cases++;
    }
    fclose(f);
    CHECK(cases >= 19, "only %d excitation cases in %s", cases, path);
    printf("excitation cases: %d\n", cases);
}

/* ---- the device on a fake chip ------------------------------------------------------- */

typedef struct {
    uint8_t p[256];
    uint8_t len;
} message_t;

#define MAX_MESSAGES 2048
static message_t messages[MAX_MESSAGES];
static int n_messages;

/* Decode everything the device sent since the last call. */
static void collect(void)
{
    fake_uart_drain();
    frame_reader_t r;
    frame_reader_init(&r);
    static uint8_t big[300];
    size_t start = 0;
    n_messages = 0;
    for (size_t i = 0; i < fake_wire_len; i++) {
        if (fake_wire[i] != 0) {
            continue;
        }
        /* device frames can be longer than the device's own receive buffer: decode here */
        size_t n = i - start, out = 0, in = 0;
        memcpy(big, fake_wire + start, n);
        while (in < n) {
            uint8_t code = big[in++];
            for (uint8_t j = 1; j < code; j++) {
                big[out++] = big[in++];
            }
            if (code != 0xFF && in < n) {
                big[out++] = 0;
            }
        }
        CHECK(out >= 3, "device frame of %zu bytes", out);
        uint16_t crc = (uint16_t)(big[out - 2] | (big[out - 1] << 8));
        CHECK(crc16_xmodem(big, out - 2) == crc, "device frame with a bad CRC");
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

static void host_send(const uint8_t *payload, size_t n)
{
    uint8_t frame[300];
    size_t len = encode_frame(payload, n, frame);
    for (size_t i = 0; i < len; i++) {
        dev_rx_byte(frame[i]);
    }
}

static uint16_t u16_at(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t u32_at(const uint8_t *p) { return u16_at(p) | ((uint32_t)u16_at(p + 2) << 16); }

static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }

typedef struct {
    uint16_t id;
    uint32_t period;
    uint16_t n;
    uint8_t block;
    uint16_t limit, timeout;
    uint8_t kind;
    uint16_t delay;
    int16_t level;
    uint8_t order;
    uint16_t taps, seed, clock;
    int16_t low, high;
} run_t;

static void send_run(const run_t *r)
{
    uint8_t p[30];
    p[0] = MSG_RUN;
    put16(p + 1, r->id);
    put16(p + 3, (uint16_t)r->period);
    put16(p + 5, (uint16_t)(r->period >> 16));
    put16(p + 7, r->n);
    p[9] = r->block;
    put16(p + 10, r->limit);
    put16(p + 12, r->timeout);
    p[14] = r->kind;
    put16(p + 15, r->delay);
    put16(p + 17, (uint16_t)r->level);
    p[19] = r->order;
    put16(p + 20, r->taps);
    put16(p + 22, r->seed);
    put16(p + 24, r->clock);
    put16(p + 26, (uint16_t)r->low);
    put16(p + 28, (uint16_t)r->high);
    host_send(p, sizeof p);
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

static void test_hello_info(void)
{
    start_device(FAULT_NONE);
    CHECK(fake_pwm == 0, "power-on duty %d", fake_pwm);
    CHECK(fake_timer_period_us == DEVICE_IDLE_PERIOD_US, "idle tick %u", fake_timer_period_us);
    collect();
    CHECK(n_messages == 0, "device spoke first (%d messages)", n_messages);
    const uint8_t hello[] = {MSG_HELLO, 1};
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 1 && messages[0].len == 25 && messages[0].p[0] == MSG_INFO, "no INFO");
    const uint8_t *p = messages[0].p;
    CHECK(p[1] == PROTOCOL_VERSION, "protocol %u", p[1]);
    /* the chip's figures are the port's (test/hal_port.h), not an Uno's */
    CHECK(u32_at(p + 5) == HAL_CLOCK_HZ, "clock %u", u32_at(p + 5));
    CHECK(u32_at(p + 9) == HAL_SAMPLE_PERIOD_MIN_US && u32_at(p + 13) == HAL_SAMPLE_PERIOD_MAX_US,
          "periods %u %u", u32_at(p + 9), u32_at(p + 13));
    CHECK(u16_at(p + 17) == DEVICE_ENCODER_CPR && u16_at(p + 19) == HAL_PWM_MAX
              && u16_at(p + 21) == DEVICE_SUPPLY_MV, "calibration");
    CHECK(p[23] == 32 && p[24] == 0, "max_block %u last_fault %u", p[23], p[24]);

    /* another protocol version is still answered with INFO */
    const uint8_t hello2[] = {MSG_HELLO, 2};
    host_send(hello2, sizeof hello2);
    collect();
    CHECK(n_messages == 1 && messages[0].p[0] == MSG_INFO, "HELLO v2 not answered");

    /* a watchdog reset is reported once, after INFO */
    start_device(FAULT_WATCHDOG_RESET);
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 2 && messages[0].p[24] == FAULT_WATCHDOG_RESET, "INFO.last_fault");
    CHECK(n_messages == 2 && messages[1].p[0] == MSG_FAULT && messages[1].p[1] == FAULT_WATCHDOG_RESET,
          "no FAULT(WATCHDOG_RESET)");
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 1 && messages[0].p[24] == 0, "fault not cleared by HELLO");
}

static void test_bad_frames(void)
{
    start_device(FAULT_NONE);
    /* bad CRC */
    uint8_t frame[64];
    const uint8_t stop[] = {MSG_STOP};
    size_t n = encode_frame(stop, 1, frame);
    frame[2] ^= 0x01;
    for (size_t i = 0; i < n; i++) {
        dev_rx_byte(frame[i]);
    }
    collect();
    const uint8_t nack_crc[] = {MSG_NACK, 0, NACK_BAD_CRC};
    expect_message(0, nack_crc, 3, "bad CRC");
    CHECK(dev_counters.rx_bad_crc == 1, "bad CRC count %u", dev_counters.rx_bad_crc);
    /* unknown type and a device-to-host type */
    const uint8_t unknown[] = {0x1F, 1, 2};
    host_send(unknown, sizeof unknown);
    const uint8_t info[] = {MSG_INFO};
    host_send(info, sizeof info);
    collect();
    const uint8_t nack_unknown[] = {MSG_NACK, 0x1F, NACK_UNKNOWN_TYPE};
    const uint8_t nack_info[] = {MSG_NACK, MSG_INFO, NACK_UNKNOWN_TYPE};
    expect_message(0, nack_unknown, 3, "unknown type");
    expect_message(1, nack_info, 3, "INFO from the host");
    /* wrong body lengths */
    const uint8_t long_stop[] = {MSG_STOP, 0};
    const uint8_t short_run[] = {MSG_RUN, 1, 2, 3};
    host_send(long_stop, sizeof long_stop);
    host_send(short_run, sizeof short_run);
    collect();
    const uint8_t nack_len_stop[] = {MSG_NACK, MSG_STOP, NACK_BAD_LENGTH};
    const uint8_t nack_len_run[] = {MSG_NACK, MSG_RUN, NACK_BAD_LENGTH};
    expect_message(0, nack_len_stop, 3, "STOP with a body");
    expect_message(1, nack_len_run, 3, "short RUN");
    /* garbage without delimiter then a good frame: the garbage is discarded */
    for (int i = 0; i < 100; i++) {
        dev_rx_byte((uint8_t)(0x55 + i));
    }
    dev_rx_byte(0);
    const uint8_t hb[] = {MSG_HEARTBEAT};
    host_send(hb, 1);
    collect();
    CHECK(n_messages == 1 && messages[0].p[0] == MSG_HEARTBEAT && messages[0].len == 6
              && messages[0].p[5] == STATE_IDLE, "no HEARTBEAT after garbage");
    CHECK(dev_counters.rx_bad_frame == 1, "bad frames %u", dev_counters.rx_bad_frame);
    /* STOP while idle: ACK */
    host_send(stop, 1);
    collect();
    const uint8_t ack_stop[] = {MSG_ACK, MSG_STOP};
    expect_message(0, ack_stop, 2, "STOP idle");
}

static void test_run_parameters(void)
{
    start_device(FAULT_NONE);
    const run_t good = {1, 1000, 10, 5, 256, 0, EXCITATION_PRBS, 0, 0, 7, 0x60, 1, 1, -10, 10};
    run_t bad[9];
    for (int i = 0; i < 9; i++) {
        bad[i] = good;
    }
    bad[0].period = HAL_SAMPLE_PERIOD_MIN_US - 1;
    bad[1].period = HAL_SAMPLE_PERIOD_MAX_US + 1;
    bad[2].n = 0;
    bad[3].block = 0;
    bad[4].block = 33;
    bad[5].kind = 3;
    bad[6].order = 17;
    bad[7].seed = 0;
    bad[8].clock = 0;
    for (int i = 0; i < 9; i++) {
        send_run(&bad[i]);
        collect();
        const uint8_t want[] = {MSG_NACK, MSG_RUN, NACK_BAD_PARAMETER};
        expect_message(0, want, 3, "bad RUN");
        CHECK(fake_timer_period_us == DEVICE_IDLE_PERIOD_US, "bad RUN %d retimed", i);
    }
    send_run(&good);
    send_run(&good);
    collect();
    const uint8_t ack_run[] = {MSG_ACK, MSG_RUN};
    const uint8_t busy[] = {MSG_NACK, MSG_RUN, NACK_BUSY};
    expect_message(0, ack_run, 2, "good RUN");
    expect_message(1, busy, 3, "RUN while running");
    CHECK(fake_timer_period_us == 1000, "sample period %u", fake_timer_period_us);

    /* the port's whole period range is accepted, and a limit above its full scale clamped */
    uint16_t edges[] = {HAL_SAMPLE_PERIOD_MIN_US, HAL_SAMPLE_PERIOD_MAX_US};
    for (int i = 0; i < 2; i++) {
        start_device(FAULT_NONE);
        run_t r = good;
        r.period = edges[i];
        r.kind = EXCITATION_STEP;
        r.level = HAL_PWM_MAX + 100;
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

/* Run an experiment to its end on the fake chip; the encoder gains k counts at tick k. */
static void run_to_end(const run_t *r, int16_t *u, int16_t *dcount, int *n_blocks, uint8_t *done)
{
    start_device(FAULT_NONE);
    send_run(r);
    collect();
    const uint8_t ack_run[] = {MSG_ACK, MSG_RUN};
    expect_message(0, ack_run, 2, "RUN");
    int16_t pwm_at[4096];
    int blocks = 0;
    int received = 0;
    for (int tick = 0; tick < r->n + 3; tick++) {
        fake_encoder = (int16_t)(fake_encoder + tick % 7);
        fake_tick();
        pwm_at[tick] = fake_pwm;
        dev_poll();
        if (tick % 10 == 0) { /* the host keeps talking */
            const uint8_t hb[] = {MSG_HEARTBEAT};
            host_send(hb, 1);
        }
        collect();
        for (int i = 0; i < n_messages; i++) {
            const uint8_t *p = messages[i].p;
            if (p[0] == MSG_SAMPLES) {
                uint16_t seq = u16_at(p + 3), k0 = u16_at(p + 9);
                uint8_t n = p[11];
                CHECK(seq == blocks, "seq %u, expected %d", seq, blocks);
                CHECK(k0 == received, "k0 %u, expected %d", k0, received);
                CHECK(u32_at(p + 5) == (uint32_t)(k0 + 1) * r->period, "t0 %u for k0 %u",
                      u32_at(p + 5), k0);
                CHECK(messages[i].len == 12 + 4 * n, "SAMPLES length");
                for (int j = 0; j < n; j++) {
                    u[received + j] = (int16_t)u16_at(p + 12 + 4 * j);
                    dcount[received + j] = (int16_t)u16_at(p + 14 + 4 * j);
                }
                received += n;
                blocks++;
            } else if (p[0] == MSG_DONE) {
                memcpy(done, p, 12);
            }
        }
    }
    /* u[k] was on the pins from tick k on; zero after the last sample */
    for (int k = 0; k < received; k++) {
        CHECK(pwm_at[k] == u[k], "duty at tick %d is %d, recorded %d", k, pwm_at[k], u[k]);
    }
    CHECK(pwm_at[r->n] == 0 && fake_pwm == 0, "output not zero after the experiment");
    CHECK(received == r->n, "received %d of %u samples", received, r->n);
    *n_blocks = blocks;
}

static void test_experiments(void)
{
    static int16_t u[4096], dcount[4096];
    uint8_t done[12];
    int blocks;

    /* step, block 32 with a shorter last block, clamped to the limit */
    run_t step = {7, 1000, 100, 32, 150, 0, EXCITATION_STEP, 3, 200, 0, 0, 0, 0, 0, 0};
    memset(done, 0, sizeof done);
    run_to_end(&step, u, dcount, &blocks, done);
    CHECK(blocks == 4, "%d blocks", blocks);
    int ok = 1;
    for (int k = 0; k < 100; k++) {
        ok &= u[k] == (k < 3 ? 0 : 150);
        ok &= dcount[k] == k % 7; /* counts gained over the period ending at tick k */
    }
    CHECK(ok, "step samples wrong");
    const uint8_t want_done[] = {MSG_DONE, 7, 0, 100, 0, 4, 0, 0, 0, 0, 0, DONE_COMPLETE};
    CHECK(memcmp(done, want_done, 12) == 0, "DONE %02x %02x %02x", done[3], done[5], done[11]);

    /* PRBS of motorid.signals, one sample per block */
    const excitation_case_t *c = &first_prbs;
    run_t prbs = {8, 200, (uint16_t)c->n, 1, 256, 0, EXCITATION_PRBS, (uint16_t)c->delay, 0,
                  (uint8_t)c->order, (uint16_t)c->taps, (uint16_t)c->seed, (uint16_t)c->clock,
                  (int16_t)c->low, (int16_t)c->high};
    run_to_end(&prbs, u, dcount, &blocks, done);
    CHECK(blocks == c->n, "%d blocks for %d samples", blocks, c->n);
    CHECK(memcmp(u, c->u, sizeof(int16_t) * (size_t)c->n) == 0, "PRBS on the wire differs");
}

static void test_stop_and_host_timeout(void)
{
    uint8_t hello[] = {MSG_HELLO, 1};
    const uint8_t stop[] = {MSG_STOP};
    run_t step = {3, 1000, 1000, 10, 256, 50, EXCITATION_STEP, 0, 100, 0, 0, 0, 0, 0, 0};

    /* STOP: DONE(STOPPED) after the samples so far, then ACK */
    start_device(FAULT_NONE);
    send_run(&step);
    for (int i = 0; i < 25; i++) {
        fake_tick();
        dev_poll();
    }
    host_send(stop, 1);
    collect();
    CHECK(fake_pwm == 0, "STOP left duty %d", fake_pwm);
    int s = n_messages;
    CHECK(s >= 5 && messages[s - 2].p[0] == MSG_DONE && messages[s - 2].p[11] == DONE_STOPPED
              && u16_at(messages[s - 2].p + 3) == 25 && u16_at(messages[s - 2].p + 5) == 3,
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
    CHECK(messages[s - 1].p[0] == MSG_DONE && messages[s - 1].p[11] == DONE_FAULT, "no DONE(FAULT)");
    const uint8_t hb[] = {MSG_HEARTBEAT};
    host_send(hb, 1);
    collect();
    CHECK(n_messages == 1 && messages[0].p[5] == STATE_FAULT, "HEARTBEAT state not FAULT");
    host_send(hello, sizeof hello);
    collect();
    CHECK(n_messages == 2 && messages[0].p[24] == FAULT_HOST_TIMEOUT && messages[1].p[0] == MSG_FAULT,
          "HELLO did not report the host timeout");

    /* HELLO while running stops the experiment first */
    start_device(FAULT_NONE);
    send_run(&step);
    fake_tick();
    host_send(hello, sizeof hello);
    collect();
    s = n_messages;
    CHECK(s >= 2 && messages[s - 2].p[0] == MSG_DONE && messages[s - 2].p[11] == DONE_STOPPED
              && messages[s - 1].p[0] == MSG_INFO, "HELLO while running");
}

static void test_tx_overflow_and_overrun(void)
{
    /* the UART sends nothing while the experiment runs: blocks are dropped and counted */
    start_device(FAULT_NONE);
    run_t step = {9, 200, 640, 32, 256, 0, EXCITATION_STEP, 0, 10, 0, 0, 0, 0, 0, 0};
    send_run(&step);
    collect();
    for (int tick = 0; tick < 642; tick++) {
        fake_tick();
        dev_poll();
        if (tick % 100 == 0) {
            const uint8_t hb[] = {MSG_HEARTBEAT};
            host_send(hb, 1); /* replies wait for room: the UART drains then */
        }
    }
    collect();
    int samples = 0, seq_sum = 0;
    uint16_t dropped = 0xFFFF, n_blocks = 0;
    for (int i = 0; i < n_messages; i++) {
        if (messages[i].p[0] == MSG_SAMPLES) {
            samples += messages[i].p[11];
            seq_sum++;
        } else if (messages[i].p[0] == MSG_DONE) {
            n_blocks = u16_at(messages[i].p + 5);
            dropped = u16_at(messages[i].p + 9);
            CHECK(u16_at(messages[i].p + 3) == 640, "DONE n_samples");
        }
    }
    CHECK(n_blocks == 20 && dropped > 0 && seq_sum + dropped == 20,
          "blocks %u, received %d, dropped %u", n_blocks, seq_sum, dropped);
    CHECK(samples == 32 * seq_sum, "samples %d", samples);

    /* the main loop stalls for a full sample ring: stop, FAULT(OVERRUN), DONE(FAULT) */
    start_device(FAULT_NONE);
    send_run(&step);
    for (int tick = 0; tick < (int)SAMPLE_RING_SIZE; tick++) {
        fake_tick();
    }
    CHECK(fake_pwm == 0, "overrun left duty %d", fake_pwm);
    dev_poll();
    collect();
    int s = n_messages;
    CHECK(s >= 2 && messages[s - 2].p[0] == MSG_FAULT && messages[s - 2].p[1] == FAULT_OVERRUN,
          "no FAULT(OVERRUN)");
    CHECK(messages[s - 1].p[0] == MSG_DONE && u16_at(messages[s - 1].p + 7) == 1
              && u16_at(messages[s - 1].p + 3) == SAMPLE_RING_SIZE - 1u
              && messages[s - 1].p[11] == DONE_FAULT, "DONE after overrun");
}

/* The port's receive-overflow and quadrature-error counters, per experiment. */
static void test_experiment_counters(void)
{
    const uint8_t stop[] = {MSG_STOP};
    const uint8_t hb[] = {MSG_HEARTBEAT};
    run_t step = {5, 1000, 40, 8, 256, 0, EXCITATION_STEP, 0, 50, 0, 0, 0, 0, 0, 0};

    /* counted from RUN on, across the 16-bit wrap of the port's counters */
    start_device(FAULT_NONE);
    fake_rx_overflows = 65530;
    fake_quadrature_errors = 65534;
    send_run(&step);
    collect();
    uint8_t done[12] = {0};
    uint8_t done_len = 0;
    for (int tick = 0; tick < 43; tick++) {
        if (tick == 5 || tick == 20 || tick == 39) {
            fake_quadrature_errors++; /* the encoder interrupt missed a step */
        }
        if (tick == 10) {
            fake_rx_overflows = (uint16_t)(fake_rx_overflows + 10u); /* a burst the port lost */
        }
        fake_tick();
        dev_poll();
        host_send(hb, 1);
        CHECK(tick >= 40 || (dev_experiment_counters.rx_overflows == 0
                             && dev_experiment_counters.quadrature_errors == 0),
              "counters set before the end, at tick %d", tick);
        collect();
        for (int i = 0; i < n_messages; i++) {
            if (messages[i].p[0] == MSG_DONE) {
                done_len = messages[i].len;
                memcpy(done, messages[i].p, sizeof done);
            }
        }
        if (tick == 41) {
            fake_quadrature_errors++; /* after the experiment: not its own */
            fake_rx_overflows++;
        }
    }
    CHECK(dev_experiment_counters.quadrature_errors == 3, "quadrature errors %u, expected 3",
          dev_experiment_counters.quadrature_errors);
    CHECK(dev_experiment_counters.rx_overflows == 10, "rx overflows %u, expected 10",
          dev_experiment_counters.rx_overflows);
    /* protocol v1's DONE is unchanged: 12 bytes, no counters */
    const uint8_t want_done[] = {MSG_DONE, 5, 0, 40, 0, 5, 0, 0, 0, 0, 0, DONE_COMPLETE};
    CHECK(done_len == 12 && memcmp(done, want_done, 12) == 0, "DONE of %u bytes", done_len);

    /* the next RUN starts from zero; STOP ends it with its own counts */
    send_run(&step);
    collect();
    CHECK(dev_experiment_counters.rx_overflows == 0
              && dev_experiment_counters.quadrature_errors == 0, "counters not cleared by RUN");
    fake_tick();
    fake_quadrature_errors = (uint16_t)(fake_quadrature_errors + 7u);
    fake_rx_overflows = (uint16_t)(fake_rx_overflows + 2u);
    fake_tick();
    dev_poll();
    host_send(stop, 1);
    collect();
    CHECK(n_messages >= 2 && messages[n_messages - 2].p[0] == MSG_DONE
              && messages[n_messages - 2].len == 12, "no DONE after STOP");
    CHECK(dev_experiment_counters.quadrature_errors == 7
              && dev_experiment_counters.rx_overflows == 2, "after STOP: quadrature %u, rx %u",
          dev_experiment_counters.quadrature_errors, dev_experiment_counters.rx_overflows);

    /* the device is idle: counting goes on in the port, not in the last experiment */
    fake_quadrature_errors++;
    fake_tick();
    dev_poll();
    CHECK(dev_experiment_counters.quadrature_errors == 7, "idle changed the counters");
}

int main(int argc, char **argv)
{
    if (argc != 4) {
        fprintf(stderr, "usage: %s frames.txt crc.txt prbs.txt\n", argv[0]);
        return 2;
    }
    test_crc_vectors(argv[2]);
    test_frame_vectors(argv[1]);
    test_excitation(argv[3]);
    test_hello_info();
    test_bad_frames();
    test_run_parameters();
    test_experiments();
    test_stop_and_host_timeout();
    test_tx_overflow_and_overrun();
    test_experiment_counters();
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
