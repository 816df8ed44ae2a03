/* make test-avr: tests/vectors/speed-loop-v2.txt through the speed loop as the Uno runs it
 * (avr/speed_loop.S, or core/speed_loop.c's C built for the AVR with PORTABLE_TICK=1), on a
 * simulated ATmega328P (simavr): every sample's u, integrator and runaway against the
 * vector's. With DIFFERENTIAL (the assembly's build), random gains, limits and signals with
 * the extremes of every field, through the assembly and through the C (built a second time
 * as speed_loop_step_c), sample by sample. The results go out of the UART ("speed loop
 * vectors on the AVR: ...", "assembly against C: ...") and the program stops (cli; sleep),
 * which ends simavr. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <stdio.h>
#include <string.h>

#include "../core/excitation.h"
#include "../core/speed_loop.h"

typedef struct {
    uint16_t start;
    int16_t kp, ki;
    uint8_t shift;
    int16_t limit, underrun_duty;
    uint16_t runaway_samples, runaway_margin;
} vector_case_t;

typedef struct {
    int16_t r, dcount, u;
    int32_t integral;
    uint8_t flags; /* 1: underrun, 2: tripped */
} vector_sample_t;

#include "speed_loop_vectors.h"

static int put(char c, FILE *f)
{
    (void)f;
    loop_until_bit_is_set(UCSR0A, UDRE0);
    UDR0 = (uint8_t)c;
    return 0;
}

static FILE out = FDEV_SETUP_STREAM(put, NULL, _FDEV_SETUP_WRITE);

#ifdef DIFFERENTIAL
void speed_loop_start_c(speed_loop_t *s, int16_t limit);
int16_t speed_loop_step_c(speed_loop_t *s, int16_t r, int16_t dcount);

static uint32_t rng_state = 2463534242u;
static uint32_t rng(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}

static void differential(void)
{
    static speed_loop_t a, c;
    unsigned long steps = 0;
    unsigned failed = 0, trips = 0;
    for (uint16_t trial = 0; trial < 300; trial++) {
        memset(&a, 0, sizeof a);
        a.gains.kp = (int16_t)(trial % 7 == 0 ? 32767 : rng() % 32768u);
        a.gains.ki = (int16_t)(trial % 5 == 0 ? 32767 : rng() % (trial % 3 ? 512u : 32768u));
        a.gains.shift = (uint8_t)(rng() % 16u);
        a.gains.runaway_samples = (uint16_t)(trial % 4 == 0 ? 0 : 1 + rng() % 60u);
        a.gains.runaway_margin = (uint16_t)(rng() % (trial % 9 == 0 ? 65536u : 200u));
        int16_t limit = (int16_t)(trial % 11 == 0 ? 0 : trial % 13 == 0 ? 32767 : rng() % 257u);
        c = a;
        speed_loop_start(&a, limit);
        speed_loop_start_c(&c, limit);
        uint16_t n = (uint16_t)(200 + rng() % 1500u);
        for (uint16_t k = 0; k < n; k++) {
            uint8_t kind = (uint8_t)(rng() % 8u);
            int16_t r = kind == 0 ? INT16_MIN : kind == 1 ? INT16_MAX : (int16_t)(rng() % 4001u) - 2000;
            int16_t d = kind == 2 ? INT16_MIN : kind == 3 ? INT16_MAX : (int16_t)(rng() % 301u) - 150;
            if (kind == 4) {
                d = (int16_t)((int16_t)(rng() % 8192u) - 4096);
            }
            int16_t ua = speed_loop_step(&a, r, d), uc = speed_loop_step_c(&c, r, d);
            steps++;
            if (ua != uc || a.integral != c.integral || a.runaway != c.runaway || a.run != c.run) {
                if (failed++ < 5) {
                    printf("trial %u sample %u: asm u %d I %ld run %u, C u %d I %ld run %u\n", trial,
                           k, ua, (long)a.integral, a.run, uc, (long)c.integral, c.run);
                }
                break;
            }
            if (a.runaway) {
                trips++;
                break; /* a trip ends the experiment */
            }
        }
    }
    printf("assembly against C on the AVR: 300 sequences, %lu samples, %u trips, %u failed\n",
           steps, trips, failed);
}
#endif

int main(void)
{
    UCSR0B = _BV(TXEN0);
    stdout = &out;
    static speed_loop_t s;
    unsigned failed = 0, checked = 0, trips = 0;
    for (uint16_t c = 0; c < N_CASES; c++) {
        vector_case_t vc;
        memcpy_P(&vc, &cases[c], sizeof vc);
        uint16_t end = c + 1 < N_CASES ? pgm_read_word(&cases[c + 1].start) : N_SAMPLES;
        memset(&s, 0, sizeof s);
        s.gains.kp = vc.kp;
        s.gains.ki = vc.ki;
        s.gains.shift = vc.shift;
        s.gains.runaway_samples = vc.runaway_samples;
        s.gains.runaway_margin = vc.runaway_margin;
        speed_loop_start(&s, vc.limit);
        for (uint16_t i = vc.start; i < end; i++) {
            vector_sample_t v;
            memcpy_P(&v, &samples[i], sizeof v);
            int16_t u;
            if (v.flags & 1) {
                speed_loop_hold(&s);
                u = duty_clamp(vc.underrun_duty, vc.limit);
            } else {
                u = speed_loop_step(&s, v.r, v.dcount);
                if (s.runaway) {
                    u = 0;
                }
            }
            trips += s.runaway != 0;
            if (u != v.u || s.integral != v.integral || (s.runaway != 0) != ((v.flags & 2) != 0)) {
                if (failed++ < 5) {
                    printf("case %u sample %u: u %d I %ld, expected u %d I %ld\n", c, i - vc.start, u,
                           (long)s.integral, v.u, (long)v.integral);
                }
            }
            checked++;
        }
    }
    printf("speed loop vectors on the AVR: %u cases, %u samples, %u trips, %u failed\n",
           (unsigned)N_CASES, checked, trips, failed);
#ifdef DIFFERENTIAL
    differential();
#endif
    cli();
    sleep_cpu();
    return 0;
}
