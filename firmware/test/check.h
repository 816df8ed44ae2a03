/* What the host test modules share (test/test_core.c, test/test_device.c). */
#ifndef MOTORID_TEST_CHECK_H
#define MOTORID_TEST_CHECK_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

extern int failures;
extern int checks;

#define CHECK(cond, ...)                                                              \
    do {                                                                              \
        checks++;                                                                     \
        if (!(cond)) {                                                                \
            failures++;                                                               \
            fprintf(stderr, "%s:%d: check failed: %s: ", __FILE__, __LINE__, #cond);  \
            fprintf(stderr, __VA_ARGS__);                                             \
            fprintf(stderr, "\n");                                                    \
        }                                                                             \
    } while (0)

#include <stdbool.h>

#include "../core/protocol.h"
#include "../core/speed_loop.h"

size_t hex_decode(const char *hex, uint8_t *out, size_t cap);
FILE *open_or_die(const char *path);
uint32_t rng(void); /* xorshift32, seeded */

static inline void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
static inline void put32(uint8_t *p, uint32_t v)
{
    put16(p, (uint16_t)v);
    put16(p + 2, (uint16_t)(v >> 16));
}
static inline uint16_t u16_at(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t u32_at(const uint8_t *p) { return u16_at(p) | ((uint32_t)u16_at(p + 2) << 16); }

/* A frame of payload with the CRC started at crc_init; its length, delimiter included. */
size_t encode_frame(const uint8_t *payload, size_t n, uint8_t *out, uint16_t crc_init);

/* docs/protocol.md's definitions, in 64-bit integers (test/test_core.c) */
excitation_params_t params_of(uint8_t kind, int low, int high, int order, int taps, int seed,
                              int clock, int delay, uint32_t repeat);
int64_t reference_value(const excitation_params_t *p, int64_t k);
typedef struct {
    int64_t integral;
    int run;
    int64_t bound;
    bool runaway;
} reference_loop_t;
speed_gains_t gains_of(int kp, int ki, int shift, int samples, int margin);
int16_t reference_step(reference_loop_t *s, const speed_gains_t *g, int limit, int r, int d);

/* test/test_device.c: the device on the fake chip; prbs is a PRBS case of motorid.signals */
typedef struct {
    int order, taps, seed, clock, delay, low, high, n;
    const int16_t *u;
} prbs_case_t;
void test_device(const prbs_case_t *prbs, const char *frames_v2);

#endif
