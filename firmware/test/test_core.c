/* Host unit tests of firmware/core, protocol v2: CRC and framing against tests/vectors, the
 * v1 weakness v2 closes, the streamed decoder, excitations against motorid.signals and the
 * definitions of docs/protocol.md, the speed loop against its definition in 64-bit integers,
 * the setpoint ring, and the device state machine on a fake chip. Run by `make test`. */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/crc16.h"
#include "../core/device.h"
#include "../core/excitation.h"
#include "../core/frame.h"
#include "../core/protocol.h"
#include "../core/setpoints.h"
#include "../core/speed_loop.h"
#include "../core/tick.h"
#include "fake_hal.h"
#include "hal_port.h"
#include "check.h"

int failures;
int checks;

/* ---- utilities ------------------------------------------------------------------------ */

size_t hex_decode(const char *hex, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (strcmp(hex, "-") == 0) {
        return 0;
    }
    for (; hex[0] && hex[1] && n < cap; hex += 2) {
        unsigned v;
        if (sscanf(hex, "%2x", &v) != 1) {
            break;
        }
        out[n++] = (uint8_t)v;
    }
    return n;
}

FILE *open_or_die(const char *path)
{
    FILE *f = fopen(path, "r");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(2);
    }
    return f;
}

static uint32_t rng_state = 12345u;
uint32_t rng(void) /* xorshift32, seeded: every run is the same */
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}


/* Encode a frame with the given CRC initial value; returns its length (delimiter included). */
size_t encode_frame(const uint8_t *payload, size_t n, uint8_t *out, uint16_t crc_init)
{
    static tx_ring_t ring;
    ring.head = ring.tail = 0;
    frame_writer_t w;
    frame_begin(&w, &ring, crc_init);
    for (size_t i = 0; i < n; i++) {
        frame_put(&w, payload[i]);
    }
    frame_end(&w);
    size_t len = tx_ring_used(&ring);
    for (size_t i = 0; i < len; i++) {
        out[i] = ring.data[(uint8_t)(ring.tail + i)];
    }
    return len;
}

/* ---- CRC -------------------------------------------------------------------------------- */

static void test_crc(const char *path, uint16_t default_init)
{
    /* the check values of both variants */
    const uint8_t check[] = "123456789";
    CHECK(crc16(check, 9, CRC16_INIT_V1) == 0x31C3, "CRC-16/XMODEM check value 0x%04x",
          crc16(check, 9, CRC16_INIT_V1));
    CHECK(crc16(check, 9, CRC16_INIT_V2) == 0x29B1, "CRC-16/CCITT-FALSE check value 0x%04x",
          crc16(check, 9, CRC16_INIT_V2));

    /* tests/vectors/crc.txt (init 0x0000), crc-v2.txt (init 0xFFFF): data crc; '-' is no data */
    FILE *f = open_or_die(path);
    char line[4096], data_hex[1100];
    int vectors = 0;
    while (fgets(line, sizeof line, f)) {
        unsigned expected, init = default_init;
        if (line[0] == '#' || sscanf(line, "%1099s %x %x", data_hex, &expected, &init) < 2) {
            continue;
        }
        uint8_t data[600];
        size_t n = strcmp(data_hex, "-") == 0 ? 0 : hex_decode(data_hex, data, sizeof data);
        uint16_t crc = crc16(data, n, (uint16_t)init);
        CHECK(crc == expected, "crc of %.16s... (init 0x%04x): 0x%04x, expected 0x%04x", data_hex,
              init, crc, expected);
        vectors++;
    }
    fclose(f);
    CHECK(vectors >= 5, "only %d crc vectors read from %s", vectors, path);
    printf("crc vectors (init 0x%04x): %d\n", default_init, vectors);
}

/* v1's CRC starts at 0: zero bytes in front of a payload leave it unchanged, so such a frame
 * passed the CRC and was refused only for its type 0. v2's start at 0xFFFF: the framing
 * itself refuses it. */
static void test_leading_zeros(void)
{
    const uint8_t stop[] = {MSG_STOP};
    const uint8_t zeros_stop[] = {0, 0, MSG_STOP};
    CHECK(crc16(stop, 1, CRC16_INIT_V1) == crc16(zeros_stop, 3, CRC16_INIT_V1),
          "v1: leading zeros changed the CRC");
    CHECK(crc16(stop, 1, CRC16_INIT_V2) != crc16(zeros_stop, 3, CRC16_INIT_V2),
          "v2: leading zeros left the CRC as it was");
    for (int v = 1; v <= 2; v++) {
        uint16_t init = v == 1 ? CRC16_INIT_V1 : CRC16_INIT_V2;
        /* the corrupted frame: COBS(00 00 04 || crc(04)) 00 */
        uint8_t body[5] = {0, 0, MSG_STOP, 0, 0};
        uint16_t crc = crc16(stop, 1, init);
        body[3] = (uint8_t)crc;
        body[4] = (uint8_t)(crc >> 8);
        uint8_t frame[16];
        size_t n = 0, code_at = 0;
        frame[n++] = 1;
        for (int i = 0; i < 5; i++) { /* a tiny COBS encoder for 5 bytes */
            if (body[i] == 0) {
                code_at = n;
                frame[n++] = 1;
            } else {
                frame[n++] = body[i];
                frame[code_at]++;
            }
        }
        frame[n++] = 0;
        frame_reader_t r;
        frame_reader_init(&r, init);
        frame_status_t st = FRAME_PENDING;
        for (size_t i = 0; i < n; i++) {
            st = frame_read_byte(&r, frame[i]);
        }
        if (v == 1) {
            CHECK(st == FRAME_OK && r.len == 3 && r.buf[0] == 0, "v1 reader: status %d", st);
        } else {
            CHECK(st == FRAME_BAD_CRC, "v2 reader: status %d, expected BAD_CRC", st);
        }
    }
}

/* ---- framing ------------------------------------------------------------------------------ */

static void test_frame_vectors(const char *path, uint16_t init)
{
    FILE *f = open_or_die(path);
    char line[4096], name[64], payload_hex[1100], frame_hex[1100];
    int vectors = 0;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#' || sscanf(line, "%63s %1099s %1099s", name, payload_hex, frame_hex) != 3) {
            continue;
        }
        uint8_t payload[300], frame[300], encoded[300];
        size_t np = hex_decode(payload_hex, payload, sizeof payload);
        size_t nf = hex_decode(frame_hex, frame, sizeof frame);
        size_t ne = encode_frame(payload, np, encoded, init);
        CHECK(ne == nf && memcmp(encoded, frame, nf) == 0, "vector %s: encoder differs", name);

        /* the receiver of that version accepts it; buffered frames up to RUN's size, longer
         * ones when streamed (SETPOINTS) */
        bool fits = np <= FRAME_RX_BUFFER || (payload[0] == MSG_SETPOINTS && np <= MAX_PAYLOAD);
        frame_reader_t r;
        frame_reader_init(&r, init);
        frame_status_t st = FRAME_PENDING;
        for (size_t i = 0; i < nf; i++) {
            st = frame_read_byte(&r, frame[i]);
        }
        if (fits) {
            size_t kept = np < FRAME_RX_BUFFER ? np : FRAME_RX_BUFFER;
            if (payload[0] == MSG_SETPOINTS && kept > 1u + BODY_SETPOINTS_HEADER) {
                kept = 1u + BODY_SETPOINTS_HEADER;
            }
            CHECK(st == FRAME_OK && r.len == np && memcmp(r.buf, payload, kept) == 0,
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
            /* under the other version's CRC it is refused */
            frame_reader_init(&r, init == CRC16_INIT_V2 ? CRC16_INIT_V1 : CRC16_INIT_V2);
            for (size_t i = 0; i < nf; i++) {
                st = frame_read_byte(&r, frame[i]);
            }
            CHECK(st == FRAME_BAD_CRC, "vector %s: accepted under the other CRC", name);
        } else {
            CHECK(st == FRAME_TOO_LONG, "vector %s: long frame status %d", name, st);
        }
        vectors++;
    }
    fclose(f);
    CHECK(vectors >= 18, "only %d frame vectors read from %s", vectors, path);
    printf("frame vectors (init 0x%04x): %d\n", init, vectors);
}

/* tests/vectors/framing-v2-rejects.txt: frames the v2 framing refuses, and what a v1 reader
 * makes of the same bytes */
static void test_framing_rejects(const char *path)
{
    FILE *f = open_or_die(path);
    char line[4096], name[64], frame_hex[1100], v1_hex[1100];
    int vectors = 0;
    while (fgets(line, sizeof line, f)) {
        if (line[0] == '#' || sscanf(line, "%63s %1099s %1099s", name, frame_hex, v1_hex) != 3) {
            continue;
        }
        uint8_t frame[300], v1_payload[300];
        size_t nf = hex_decode(frame_hex, frame, sizeof frame);
        size_t nv1 = strcmp(v1_hex, "-") == 0 ? 0 : hex_decode(v1_hex, v1_payload, sizeof v1_payload);
        for (int v = 2; v >= 1; v--) {
            frame_reader_t r;
            frame_reader_init(&r, v == 2 ? CRC16_INIT_V2 : CRC16_INIT_V1);
            frame_status_t st = FRAME_PENDING;
            int complete = 0;
            for (size_t i = 0; i < nf; i++) {
                st = frame_read_byte(&r, frame[i]);
                complete += st != FRAME_PENDING;
            }
            CHECK(complete == 1, "reject %s (v%d): %d frame ends", name, v, complete);
            if (v == 2 || nv1 == 0) {
                CHECK(st == FRAME_BAD_CRC || st == FRAME_BAD_COBS,
                      "reject %s: v%d reader status %d, expected BAD_CRC or BAD_COBS", name, v, st);
            } else {
                size_t kept = nv1 < FRAME_RX_BUFFER ? nv1 : FRAME_RX_BUFFER;
                bool fits = nv1 <= FRAME_RX_BUFFER;
                CHECK(fits ? st == FRAME_OK && r.len == nv1 && memcmp(r.buf, v1_payload, kept) == 0
                           : st == FRAME_TOO_LONG,
                      "reject %s: v1 reader status %d len %u", name, st, r.len);
            }
        }
        vectors++;
    }
    fclose(f);
    CHECK(vectors >= 5, "only %d framing rejects read from %s", vectors, path);
    printf("framing rejects: %d\n", vectors);
}

/* The decoder against a plain COBS decoder, on random payloads and on corrupted streams. */
static void test_decoder_random(void)
{
    int accepted = 0;
    for (int trial = 0; trial < 3000; trial++) {
        uint8_t payload[FRAME_RX_BUFFER], frame[64];
        size_t n = 1 + rng() % FRAME_RX_BUFFER;
        for (size_t i = 0; i < n; i++) {
            payload[i] = (uint8_t)(rng() % 3 == 0 ? 0 : rng());
        }
        payload[0] = (uint8_t)(1 + rng() % 0x1F); /* not a streamed type */
        if (payload[0] == MSG_SETPOINTS) {
            payload[0] = MSG_RUN;
        }
        size_t nf = encode_frame(payload, n, frame, CRC16_INIT_V2);
        frame_reader_t r;
        frame_reader_init(&r, CRC16_INIT_V2);
        frame_status_t st = FRAME_PENDING;
        for (size_t i = 0; i < nf; i++) {
            st = frame_read_byte(&r, frame[i]);
        }
        CHECK(st == FRAME_OK && r.len == n && memcmp(r.buf, payload, n) == 0,
              "random frame %d: status %d", trial, st);
        /* damage one byte (not the delimiter): never accepted with a different payload */
        size_t at = rng() % (nf - 1);
        frame[at] = (uint8_t)(frame[at] ^ (1u + rng() % 255u));
        for (size_t i = 0; i < nf; i++) {
            st = frame_read_byte(&r, frame[i]);
            if (st == FRAME_OK) {
                accepted += !(r.len == n && memcmp(r.buf, payload, n) == 0);
            }
        }
    }
    CHECK(accepted == 0, "%d damaged frames accepted with a wrong payload", accepted);
}

/* ---- excitations -------------------------------------------------------------------------- */

typedef struct {
    char kind[8];
    int order, taps, seed, clock, delay, low, high, n;
    int16_t u[20000];
} signal_case_t;

static signal_case_t first_prbs;

static int read_signal_case(FILE *f, signal_case_t *c)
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

excitation_params_t params_of(uint8_t kind, int low, int high, int order, int taps,
                                     int seed, int clock, int delay, uint32_t repeat)
{
    excitation_params_t p;
    memset(&p, 0, sizeof p);
    p.kind = kind;
    p.low = (int16_t)low;
    p.high = (int16_t)high;
    p.order = (uint8_t)order;
    p.taps = (uint16_t)taps;
    p.seed = (uint16_t)seed;
    p.clock_period = (uint16_t)clock;
    p.delay = (uint16_t)delay;
    p.repeat = repeat;
    return p;
}

/* PRBS and step against the duties motorid.signals writes at test time (prbs_vectors.py). */
static void test_excitation_signals(const char *path)
{
    FILE *f = open_or_die(path);
    static signal_case_t c;
    int cases = 0;
    while (read_signal_case(f, &c)) {
        bool prbs = strcmp(c.kind, "prbs") == 0;
        excitation_params_t p = params_of(prbs ? EXCITATION_PRBS : EXCITATION_STEP, c.low, c.high,
                                          c.order, c.taps, c.seed, c.clock, c.delay, 0);
        excitation_t e;
        excitation_start(&e, &p);
        int first_diff = -1;
        for (int k = 0; k < c.n; k++) {
            if (excitation_next(&e, &p) != c.u[k] && first_diff < 0) {
                first_diff = k;
            }
        }
        CHECK(first_diff < 0, "%s order %d seed %d: differs from motorid.signals at sample %d",
              c.kind, c.order, c.seed, first_diff);
        if (cases == 0) {
            first_prbs = c;
        }
        cases++;
    }
    fclose(f);
    CHECK(cases >= 19, "only %d excitation cases in %s", cases, path);
    printf("excitation cases: %d\n", cases);
}

/* docs/protocol.md's definitions, directly (64-bit, C99 division), for sample k. */
int64_t reference_value(const excitation_params_t *p, int64_t k)
{
    int64_t j = k - p->delay;
    if (j < 0) {
        return 0;
    }
    if (p->repeat != 0) {
        j %= (int64_t)p->repeat;
    }
    switch (p->kind) {
    case EXCITATION_STEP:
        return p->high;
    case EXCITATION_SQUARE:
        return (j / p->clock_period) % 2 == 0 ? p->high : p->low;
    case EXCITATION_RAMP: {
        int64_t m = j < p->clock_period ? j : p->clock_period;
        return p->low + ((int64_t)(p->high - p->low) * m) / p->clock_period; /* truncates */
    }
    default: { /* PRBS: the LFSR from seed, stepped j / clock_period times */
        uint32_t state = p->seed;
        for (int64_t s = 0; s < j / p->clock_period; s++) {
            uint32_t lsb = state & 1u;
            state >>= 1;
            if (lsb) {
                state ^= p->taps;
            }
        }
        return (state & 1u) ? p->high : p->low;
    }
    }
}

static void check_against_reference(excitation_params_t p, int n, const char *what)
{
    excitation_params_t q = p; /* excitation_start may rewrite a SQUARE's kind */
    excitation_t e;
    excitation_start(&e, &q);
    int first_diff = -1;
    int64_t want = 0, got = 0;
    for (int k = 0; k < n; k++) {
        int16_t v = excitation_next(&e, &q);
        int64_t r = reference_value(&p, k);
        if (v != r && first_diff < 0) {
            first_diff = k;
            want = r;
            got = v;
        }
    }
    CHECK(first_diff < 0, "%s (low %d high %d clock %u delay %u repeat %u): sample %d is %" PRId64
          ", expected %" PRId64, what, p.low, p.high, p.clock_period, p.delay, p.repeat,
          first_diff, got, want);
}

static void test_excitation_definitions(void)
{
    int cases = 0;
    /* ramps: both directions, the extreme span, lengths 1 .. 65535, with and without repeat */
    const int spans[][2] = {{0, 100}, {100, -100}, {-32768, 32767}, {32767, -32768}, {-5, 7},
                            {250, 250}, {-1, 1}, {3, -32768}};
    const int lengths[] = {1, 2, 3, 7, 100, 333, 1000, 4097, 65535};
    for (size_t a = 0; a < sizeof spans / sizeof spans[0]; a++) {
        for (size_t b = 0; b < sizeof lengths / sizeof lengths[0]; b++) {
            int clock = lengths[b];
            int n = clock < 3000 ? clock + 200 : 3000;
            excitation_params_t p = params_of(EXCITATION_RAMP, spans[a][0], spans[a][1], 0, 0, 0,
                                              clock, (int)(a % 3) * 5, 0);
            check_against_reference(p, n, "ramp");
            p.repeat = (uint32_t)(clock / 2 + 3);
            check_against_reference(p, 3 * (int)p.repeat + 50, "repeated ramp");
            cases += 2;
        }
    }
    /* a ramp that never reaches its end within the experiment */
    check_against_reference(params_of(EXCITATION_RAMP, -32768, 32767, 0, 0, 0, 65535, 0, 0), 65535 + 10,
                            "full ramp");
    cases++;
    /* squares: half periods 1 .. 1000, delays, repeat at and off the period */
    const int halves[] = {1, 2, 3, 10, 333, 1000};
    for (size_t b = 0; b < sizeof halves / sizeof halves[0]; b++) {
        int h = halves[b];
        excitation_params_t p = params_of(EXCITATION_SQUARE, -120, 80, 0, 0, 0, h, 7, 0);
        check_against_reference(p, 6 * h + 40, "square");
        p.repeat = (uint32_t)(3 * h);
        check_against_reference(p, 10 * h + 40, "repeated square (odd multiple)");
        p.repeat = (uint32_t)(2 * h + 1);
        check_against_reference(p, 10 * h + 40, "repeated square");
        cases += 3;
    }
    /* PRBS restarted from its seed at every repeat, steps with delay and repeat */
    excitation_params_t p = params_of(EXCITATION_PRBS, -50, 70, 7, 0x60, 5, 3, 11, 100);
    check_against_reference(p, 1000, "repeated prbs");
    p = params_of(EXCITATION_PRBS, 0, 1, 16, 0xB400, 0xACE1, 1, 0, 65537);
    check_against_reference(p, 70000, "prbs16 repeated after its period");
    p = params_of(EXCITATION_STEP, 0, -77, 0, 0, 0, 0, 9, 5);
    check_against_reference(p, 100, "repeated step");
    cases += 3;
    printf("excitation definitions: %d\n", cases);
}

/* tests/vectors/excitation-v2.txt: the RUN fields and the values at samples k0 .. k0+n-1 */
static void test_excitation_vectors(const char *path)
{
    FILE *f = open_or_die(path);
    static char line[16384];
    int vectors = 0;
    while (fgets(line, sizeof line, f)) {
        char name[64];
        unsigned kind, order, taps, seed, clock, delay;
        unsigned long k0, n, repeat;
        int low, high, used;
        if (line[0] == '#' || sscanf(line, "%63s %u %lu %lu %lu %u %d %d %u %u %u %u%n", name, &kind,
                                     &k0, &n, &repeat, &delay, &low, &high, &order, &taps, &seed,
                                     &clock, &used) != 12) {
            continue;
        }
        CHECK(strlen(line) < sizeof line - 1, "excitation vector %s: line longer than %u", name,
              (unsigned)sizeof line);
        excitation_params_t p = params_of((uint8_t)kind, low, high, (int)order, (int)taps, (int)seed,
                                          (int)clock, (int)delay, (uint32_t)repeat);
        excitation_t e;
        excitation_start(&e, &p);
        for (unsigned long k = 0; k < k0; k++) {
            excitation_next(&e, &p);
        }
        const char *at = line + used;
        int bad = 0;
        unsigned long read = 0;
        for (unsigned long i = 0; i < n; i++) {
            int want, len;
            if (sscanf(at, "%d%n", &want, &len) != 1) {
                break;
            }
            at += len;
            read++;
            int16_t got = excitation_next(&e, &p);
            if (got != want && bad++ == 0) {
                CHECK(0, "excitation vector %s: sample %lu is %d, expected %d", name, k0 + i, got,
                      want);
            }
        }
        CHECK(read == n, "excitation vector %s: %lu of %lu values", name, read, n);
        checks++;
        vectors++;
    }
    fclose(f);
    CHECK(vectors >= 10, "only %d excitation vectors read from %s", vectors, path);
    printf("excitation vectors: %d\n", vectors);
}

/* ---- the speed loop -------------------------------------------------------------------- */

static int64_t sat(int64_t x, int64_t lo, int64_t hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* docs/protocol.md section 3, in 64-bit integers */
int16_t reference_step(reference_loop_t *s, const speed_gains_t *g, int limit, int r, int d)
{
    int64_t e = sat((int64_t)r - 16 * (int64_t)d, INT16_MIN, INT16_MAX);
    int64_t p = g->kp * e;
    int64_t i_new = sat(s->integral + g->ki * e, INT32_MIN, INT32_MAX);
    int64_t x = sat(p + i_new, INT32_MIN, INT32_MAX);
    int64_t v = x >= 0 ? x >> g->shift : -((-x - 1) >> g->shift) - 1; /* floor */
    int64_t u = sat(v, -limit, limit);
    if (!((v > limit && e > 0) || (v < -limit && e < 0))) {
        s->integral = i_new;
    }
    if (g->runaway_samples > 0) {
        bool toward = limit != 0 && ((u == limit && e > 0) || (u == -limit && e < 0));
        if (!toward) {
            s->run = 0;
        } else {
            int64_t size = e < 0 ? -e : e;
            if (s->run == 0) {
                s->bound = size + 16 * (int64_t)g->runaway_margin;
            }
            s->run++;
            if (s->run >= g->runaway_samples && size > s->bound) {
                s->runaway = true;
            }
        }
    }
    return (int16_t)u;
}

speed_gains_t gains_of(int kp, int ki, int shift, int samples, int margin)
{
    speed_gains_t g;
    memset(&g, 0, sizeof g);
    g.kp = (int16_t)kp;
    g.ki = (int16_t)ki;
    g.shift = (uint8_t)shift;
    g.runaway_samples = (uint16_t)samples;
    g.runaway_margin = (uint16_t)margin;
    return g;
}

/* n samples of (r, dcount) through the device's loop and the reference; 0 on agreement */
static int compare_loop(const speed_gains_t *g, int limit, const int16_t *r, const int16_t *d, int n,
                        const char *what)
{
    speed_loop_t s;
    memset(&s, 0, sizeof s);
    s.gains = *g;
    speed_loop_start(&s, (int16_t)limit);
    reference_loop_t ref = {0, 0, 0, false};
    for (int k = 0; k < n; k++) {
        int16_t u = speed_loop_step(&s, r[k], d[k]);
        int16_t want = reference_step(&ref, g, limit, r[k], d[k]);
        if (u != want || s.integral != ref.integral || (s.runaway != 0) != ref.runaway) {
            CHECK(0, "%s: sample %d (r %d, dcount %d): u %d I %" PRId32 " runaway %u, expected u %d"
                  " I %" PRId64 " runaway %d", what, k, r[k], d[k], u, s.integral, s.runaway,
                  want, ref.integral, ref.runaway);
            return 1;
        }
    }
    checks++;
    return 0;
}

static void test_speed_loop_definition(void)
{
    static int16_t r[4000], d[4000];
    int sequences = 0;
    /* random gains, limits and signals, with the extremes of every field */
    for (int trial = 0; trial < 400; trial++) {
        int kp = trial % 7 == 0 ? 32767 : (int)(rng() % 32768u);
        int ki = trial % 5 == 0 ? 32767 : (int)(rng() % (trial % 3 ? 512u : 32768u));
        int shift = (int)(rng() % 16u);
        int limit = trial % 11 == 0 ? 0 : (int)(rng() % (HAL_PWM_MAX + 1u));
        if (trial % 13 == 0) {
            limit = 32767;
        }
        int samples = trial % 4 == 0 ? 0 : 1 + (int)(rng() % 60u);
        int margin = (int)(rng() % (trial % 9 == 0 ? 65536u : 200u));
        speed_gains_t g = gains_of(kp, ki, shift, samples, margin);
        int n = 200 + (int)(rng() % 3000u);
        for (int k = 0; k < n; k++) {
            int kind = (int)(rng() % 8u);
            r[k] = (int16_t)(kind == 0 ? INT16_MIN : kind == 1 ? INT16_MAX : (int)(rng() % 4001u) - 2000);
            d[k] = (int16_t)(kind == 2 ? INT16_MIN : kind == 3 ? INT16_MAX : (int)(rng() % 301u) - 150);
            if (kind == 4) {
                d[k] = (int16_t)((int)(rng() % 8192u) - 4096); /* 16 dcount beyond 16 bits */
            }
        }
        compare_loop(&g, limit, r, d, n, "random");
        sequences++;
    }
    /* a motor: dcount follows the duty with a lag; the integrator winds against the limit */
    for (int trial = 0; trial < 50; trial++) {
        speed_gains_t g = gains_of(200 + trial * 37, 10 + trial * 5, 6 + trial % 6, 40, 20);
        int n = 3000;
        int limit = 60 + trial * 4;
        speed_loop_t s;
        memset(&s, 0, sizeof s);
        s.gains = g;
        speed_loop_start(&s, (int16_t)limit);
        double w = 0;
        for (int k = 0; k < n; k++) {
            r[k] = (int16_t)((k / 500) % 2 ? 400 : -300);
            d[k] = (int16_t)(w + ((int)(rng() % 3u) - 1));
            int16_t u = speed_loop_step(&s, r[k], d[k]);
            w += (u * 0.2 - w) * 0.05;
        }
        compare_loop(&g, limit, r, d, n, "motor");
        sequences++;
    }
    printf("speed loop sequences: %d\n", sequences);
}

/* tests/vectors/speed-loop-v2.txt: one sample a line, the cases in order from k = 0 */
static void test_speed_loop_vectors(const char *path)
{
    FILE *f = open_or_die(path);
    char line[512], name[64], current[64] = "";
    speed_loop_t s;
    int cases = 0, samples = 0, trips = 0, underruns = 0, bad = 0;
    bool ended = false;
    while (fgets(line, sizeof line, f)) {
        int k, kp, ki, shift, limit, underrun_duty, runaway_samples, runaway_margin, r, dcount;
        int underrun, u_want, tripped;
        long long integral_want;
        if (line[0] == '#' || sscanf(line, "%63s %d %d %d %d %d %d %d %d %d %d %d %d %lld %d", name,
                                     &k, &kp, &ki, &shift, &limit, &underrun_duty, &runaway_samples,
                                     &runaway_margin, &r, &dcount, &underrun, &u_want,
                                     &integral_want, &tripped) != 15) {
            continue;
        }
        if (strcmp(name, current) != 0) {
            CHECK(k == 0, "speed loop case %s starts at k = %d", name, k);
            memset(&s, 0, sizeof s);
            s.gains = gains_of(kp, ki, shift, runaway_samples, runaway_margin);
            speed_loop_start(&s, (int16_t)limit);
            snprintf(current, sizeof current, "%s", name);
            cases++;
            bad = 0;
            ended = false;
        }
        CHECK(!ended, "speed loop case %s goes on after its trip (k = %d)", name, k);
        int16_t u;
        if (underrun) {
            speed_loop_hold(&s);
            u = duty_clamp((int16_t)underrun_duty, (int16_t)limit);
            underruns++;
        } else {
            u = speed_loop_step(&s, (int16_t)r, (int16_t)dcount);
            if (s.runaway) {
                u = 0; /* the device applies 0 at the sample that detects a runaway */
            }
        }
        ended = s.runaway;
        trips += s.runaway;
        if ((u != u_want || s.integral != integral_want || (s.runaway != 0) != (tripped != 0)) &&
            bad++ == 0) {
            CHECK(0, "speed loop case %s, k = %d (r %d, dcount %d%s): u %d I %" PRId32
                  " tripped %u, expected u %d I %lld tripped %d", name, k, r, dcount,
                  underrun ? ", underrun" : "", u, s.integral, s.runaway, u_want, integral_want,
                  tripped);
        }
        checks++;
        samples++;
    }
    fclose(f);
    CHECK(cases >= 5 && trips >= 1 && underruns >= 1, "speed loop vectors: %d cases, %d trips, %d "
          "underruns read from %s", cases, trips, underruns, path);
    printf("speed loop vectors: %d cases, %d samples\n", cases, samples);
}

static void test_speed_loop_behaviour(void)
{
    /* anti-windup: saturated toward e, I stays; off the limit, I moves again */
    speed_gains_t g = gains_of(0, 100, 4, 0, 0);
    speed_loop_t s;
    memset(&s, 0, sizeof s);
    s.gains = g;
    speed_loop_start(&s, 50);
    int16_t u = 0;
    for (int k = 0; k < 100; k++) {
        u = speed_loop_step(&s, 1000, 0); /* e = 1000: v grows by 100000 / 16 a sample */
    }
    CHECK(u == 50, "saturated duty %d", u);
    CHECK(s.integral <= 100000 + 50 * 16 + 100000, "I wound up to %" PRId32, s.integral);
    u = speed_loop_step(&s, -1000, 0);
    CHECK(s.integral < 100000, "I held against a reversed error: %" PRId32, s.integral);

    /* runaway: a motor turning the other way (a swapped encoder) trips within the run's
     * samples; the same motor wired right approaches the setpoint and never trips */
    for (int swapped = 0; swapped <= 1; swapped++) {
        g = gains_of(400, 20, 4, 40, 10);
        memset(&s, 0, sizeof s);
        s.gains = g;
        speed_loop_start(&s, 200);
        double w = 0;
        int tripped = -1;
        for (int k = 0; k < 2000 && tripped < 0; k++) {
            int16_t dcount = (int16_t)((swapped ? -w : w) + 0.5 * (swapped ? -1 : 1));
            u = speed_loop_step(&s, 16 * 30, dcount); /* 30 counts a period */
            w += (u * 0.25 - w) * 0.04;
            if (s.runaway) {
                tripped = k;
            }
        }
        if (swapped) {
            CHECK(tripped >= 0 && tripped < 40 + 40, "swapped encoder: runaway at %d", tripped);
        } else {
            CHECK(tripped < 0, "a step response tripped the runaway detection at %d", tripped);
        }
    }
}

/* ---- the setpoint ring ------------------------------------------------------------------ */

static void test_setpoint_ring(void)
{
    static setpoint_ring_t ring;
    setpoint_ring_clear(&ring);
    int16_t v = 0;
    CHECK(!setpoint_take(&ring, &v), "empty ring gave a value"); /* sample 0 underruns */
    /* values for 1 .. 64 fit; 65 is a whole ring ahead */
    for (uint32_t k = 1; k <= 65; k++) {
        setpoint_stage(&ring, k, (int16_t)(1000 + k));
        setpoint_commit_t c = setpoint_commit(&ring, k);
        CHECK(c == (k <= 64 ? SETPOINT_STORED : SETPOINT_FULL), "commit of %u: %d", k, c);
    }
    CHECK(setpoint_level(&ring) == 64, "level %u", setpoint_level(&ring));
    /* a value for a sample already applied is late; a second value for a stored sample does not
     * replace the first */
    CHECK(setpoint_commit(&ring, 0) == SETPOINT_LATE, "sample 0 not late");
    setpoint_stage(&ring, 5, -5);
    CHECK(setpoint_commit(&ring, 5) == SETPOINT_STORED, "duplicate refused");
    for (uint32_t k = 1; k <= 64; k++) {
        v = 0;
        CHECK(setpoint_take(&ring, &v) && v == (int16_t)(1000 + k), "sample %u: %d", k, v);
    }
    CHECK(setpoint_level(&ring) == 0, "level after taking %u", setpoint_level(&ring));
    /* a slot emptied by its sample is not found by the sample a lap later */
    CHECK(!setpoint_take(&ring, &v), "sample 65 found the value of sample 1");
    /* a staged value that was never committed (its frame failed its CRC) is not found */
    setpoint_stage(&ring, 66, 77);
    CHECK(!setpoint_take(&ring, &v), "an uncommitted value was taken");
    /* 300 laps later, with nothing sent, every sample underruns (no stale lap matches) */
    int found = 0;
    for (int k = 0; k < 64 * 300; k++) {
        found += setpoint_take(&ring, &v);
    }
    CHECK(found == 0, "%d stale values found", found);
    /* the 16-bit halves of the cursor carry into the high half */
    setpoint_ring_clear(&ring);
    ring.next_lo = 0xFFFE;
    uint32_t k = 0xFFFEu;
    setpoint_stage(&ring, k + 1, 9);
    setpoint_commit(&ring, k + 1);
    setpoint_stage(&ring, k + 2, 10);
    setpoint_commit(&ring, k + 2);
    CHECK(!setpoint_take(&ring, &v), "0xFFFE");
    CHECK(setpoint_take(&ring, &v) && v == 9, "0xFFFF: %d", v);
    CHECK(setpoint_next(&ring) == 0x10000u, "next %08x", setpoint_next(&ring));
    CHECK(setpoint_take(&ring, &v) && v == 10, "0x10000: %d", v);
}

int main(int argc, char **argv)
{
    if (argc != 3) {
        fprintf(stderr, "usage: %s VECTOR_DIR prbs.txt\n", argv[0]);
        return 2;
    }
    char path[512];
#define VECTOR(file) (snprintf(path, sizeof path, "%s/%s", argv[1], file), path)
    test_crc(VECTOR("crc.txt"), CRC16_INIT_V1);
    test_crc(VECTOR("crc-v2.txt"), CRC16_INIT_V2);
    test_leading_zeros();
    test_frame_vectors(VECTOR("frames.txt"), CRC16_INIT_V1);
    test_frame_vectors(VECTOR("frames-v2.txt"), CRC16_INIT_V2);
    test_framing_rejects(VECTOR("framing-v2-rejects.txt"));
    test_decoder_random();
    test_excitation_signals(argv[2]);
    test_excitation_definitions();
    test_excitation_vectors(VECTOR("excitation-v2.txt"));
    test_speed_loop_definition();
    test_speed_loop_vectors(VECTOR("speed-loop-v2.txt"));
    test_speed_loop_behaviour();
    test_setpoint_ring();
    prbs_case_t prbs = {first_prbs.order, first_prbs.taps, first_prbs.seed, first_prbs.clock,
                        first_prbs.delay, first_prbs.low, first_prbs.high, first_prbs.n,
                        first_prbs.u};
    test_device(&prbs, VECTOR("frames-v2.txt"));
#undef VECTOR
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}
