/* uno-sim: the real motorid firmware ELF on a simulated Arduino Uno, driving a simulated
 * DC motor with a quadrature encoder and a current sensor, UART0 bridged to a pseudo-terminal.
 *
 *   uno-sim --elf build/motorid-uno.elf --pty-file /tmp/x/pty --log /tmp/x/log \
 *           --J 2e-5 --b 1e-5 --R 2 --L 2e-3 --K1 0.05 --K2 0.05 --supply 12 --cpr 1200 \
 *           --current-sense 1 --current-mv-per-a 185 --current-zero-mv 2500
 *
 * The pty path is printed on stdout ("pty /dev/pts/N") and written to --pty-file once the
 * firmware has switched its UART receiver on; hand it to the host (`motorid run --port ...`).
 *
 * Physics: the bridge output is supply x direction x (PWM pin high) cycle by cycle, averaged
 * over each sub-step (--step-us, default 4 us), and the motor of motorid.motor is advanced
 * with its exact zero-order hold over that sub-step; the encoder pins follow
 * floor(theta * cpr / 2 pi) (--swap-encoder: A and B wired the other way round). --drift
 * PARAM=FACTOR@T0[:T1] multiplies a parameter by FACTOR from simulated time T0 on, or ramps it
 * there linearly until T1 (the plant is re-discretised, its state kept). Simulated time is
 * paced to the wall clock.
 *
 * Current: the plant's armature current i goes through a sensor (--current-sense 1:
 * zero + mV/A * i, 2: zero + mV/A * |i|, 0: none) with Gaussian noise (--current-noise-mv RMS,
 * --current-seed) onto A0, clipped to 0..ref; the ADC's sample-and-hold closes 1.5 ADC clocks
 * (12 us) after the firmware starts a conversion, and the conversion reads
 * floor(V * 1024 / ref), at most 1023, as the ATmega's does.
 *
 * The serial link (sim/link.h): the line's timing both ways, the ATmega's receiver of three
 * characters (a fourth unread one is lost and sets DOR0), and faults on demand:
 * --fault-rate P of each byte dropped, duplicated or corrupted (--fault-kinds,
 * --fault-direction rx|tx|both, --fault-seed, --fault-from and --fault-until: only between
 * those simulated times), --drop-block SEQ (that SAMPLES message of every experiment lost),
 * --stall-at K (SAMPLES from sample K on, that DONE and the HEARTBEATs up to the next RUN
 * lost: the device falls silent).
 *
 * The log (--log) gets one line per change of the applied duty, measured over windows of
 * 16384 cycles (1.024 ms):
 *   duty <sim_us> <wall_monotonic_ns> <sim_us_of_last_received_byte> <duty_of_256>
 * and, as they happen:
 *   adc <sim_us> <plant_current_A> <sensor_mV> <code>   (--log-current; at the hold)
 *   tick <sim_us> <encoder_count>                       (--trace; sample interrupt entry)
 *   rx <sim_us> <byte>                                  (--trace; a byte received)
 *   fault <sim_us> rx|tx drop|duplicate|corrupt <byte> [<corrupted>]
 *   lost <sim_us> block seq <seq> k0 <k0> n <n>         (--drop-block)
 *   stalled <sim_us> block seq <seq> k0 <k0> n <n>, stalled <sim_us> done   (--stall-at)
 *   overrun <sim_us> <byte>                             (the receiver lost a character)
 *   drift <sim_us> J=.. b=.. R=.. L=.. K1=.. K2=..      (the plant's parameters now)
 *   status <sim_s> cpu <busy_fraction> stack <bytes>    (every --status-every seconds)
 * and on exit (SIGTERM, SIGINT or --duration):
 *   isr sample <count> <min_cycles> <max_cycles> <mean_cycles>  (Timer1 compare A: its own
 *       cycles, without the interrupts it lets in)
 *   isr encoder <count> <min_cycles> <max_cycles> <mean_cycles> (INT0 and INT1)
 *   isr uart <count> <min_cycles> <max_cycles> <mean_cycles>    (USART RX and UDRE)
 *   cpu <busy_fraction>
 *   time <sim_s> <wall_s> <lag_dropped_s>
 *   uart <rx_bytes> <tx_bytes>
 *   faults rx <drop> <duplicate> <corrupt> tx <drop> <duplicate> <corrupt>
 *   frames <tx_frames> lost <n> stalled <n>
 *   receiver_overruns <n>
 *   pty_dropped <n>                        (device bytes the host never read, over 1 MB)
 *   stack <bytes>                          (deepest stack, from --ram-end: painted RAM)
 *   encoder <counts>
 *   quadrature <jumps> <firmware_errors>   (jumps made by --encoder-jump; the firmware's count)
 *   rx_overflows <firmware_count>          (received bytes the firmware lost)
 *   watchdog <WDTCSR>                                          (the watchdog as left armed)
 * The firmware's counts are read from its RAM, at the addresses its ELF gives the variables
 * quadrature_errors and rx_overflows (avr/hal_avr.c); -1 where the ELF has no such symbol.
 *
 * --encoder-jump <s> moves the encoder pins two states at once at simulated time s (both
 * change in the same cycle), once, as a glitch on both lines would: an illegal quadrature
 * transition. The firmware counts it and leaves its count as it was, so its count stays the
 * shaft's while the pins run two states ahead of the shaft (at rest both pins are then low:
 * after a watchdog reset simavr would slow down, see drive_encoder()).
 */
#define _GNU_SOURCE
#include <getopt.h>
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <avr_adc.h>
#include <avr_ioport.h>
#include <avr_timer.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_interrupts.h>

#include "link.h"
#include "motor_plant.h"

#define FREQUENCY 16000000u
#define TIMER1_COMPA_VECTOR 11 /* ATmega328P */
#define INT0_VECTOR 1
#define INT1_VECTOR 2
#define USART_RX_VECTOR 18
#define USART_UDRE_VECTOR 19
#define DUTY_WINDOW_CYCLES 16384u
#define UCSR0B_ADDR 0xC1 /* data-space address */
#define RXEN0_BIT (1u << 4)
#define WDTCSR_ADDR 0x60
#define RAMEND 0x8FFu
#define STACK_PAINT 0xA5u
/* The ADC's sample-and-hold closes 1.5 ADC clocks after a conversion starts: 192 cycles at
 * the firmware's prescaler of 128 */
#define ADC_HOLD_CYCLES 192u
#define MAX_DRIFTS 8
#define DRIFT_EVERY_STEPS 2500u /* re-discretise a ramping plant every 10 ms (4 us steps) */
#define PORTD_ADDR 0x2B
#define PWM_PORT_BIT (1u << 6) /* PD6 */
#define TCCR0A_ADDR 0x44
#define COM0A1_BIT (1u << 7)

typedef struct {
    avr_cycle_count_t start, min, max, total, count;
} isr_stats_t;

/* --drift PARAM=FACTOR@T0[:T1]: the parameter times FACTOR from T0 on (a step), or ramped
 * linearly from 1 at T0 to FACTOR at T1 */
typedef struct {
    int param; /* index into motor_params_t as an array of doubles: J b R L K1 K2 */
    double factor, t0, t1;
} drift_t;

/* The current sensor in front of A0 and the ADC's quantisation */
typedef struct {
    int sense;           /* 0 none (the pin at 0 V), 1 bidirectional, 2 magnitude */
    double mv_per_a, zero_mv, ref_mv, noise_mv;
    uint64_t rng;
    int log;             /* --log-current: one line per conversion */
    int pending;         /* a conversion's hold is due */
} sensor_t;

typedef struct {
    avr_t *avr;
    motor_plant_t plant;
    motor_params_t base;  /* the plant's parameters before any drift */
    motor_params_t now;   /* as they are now */
    drift_t drifts[MAX_DRIFTS];
    int n_drifts;
    double drift_logged_s;
    unsigned long drift_steps;
    sensor_t sensor;
    int swap_encoder;     /* A and B wired the wrong way round */
    double supply;
    double counts_per_rad;
    avr_cycle_count_t step_cycles;
    FILE *log;
    int trace;

    /* bridge inputs */
    int pwm_level, oc0a_level, dir1, dir2;
    avr_cycle_count_t pwm_since, high_cycles;

    /* encoder outputs */
    avr_irq_t *enc_a, *enc_b;
    long long encoder_count;  /* the shaft's count */
    long long encoder_offset; /* pins minus shaft: 2 per --encoder-jump made */
    avr_cycle_count_t jump_cycle; /* 0: no jump */
    unsigned jumps;

    /* firmware counters, data-space addresses (0: not in the ELF) */
    uint16_t fw_quadrature_errors, fw_rx_overflows;

    /* applied-duty log */
    double window_signed_high;
    avr_cycle_count_t window_cycles;
    long last_duty;
    int logged_any;

    /* host -> device bytes */
    unsigned steps;
    const char *pty_file;
    int announced; /* the pty path was published: the firmware's receiver is on */

    /* measurements */
    isr_stats_t isr_sample, isr_encoder, isr_uart;
    avr_cycle_count_t tick_own_cycles; /* the sample interrupt's, without those it lets in */
    avr_cycle_count_t sleep_cycles, last_step_cycle;
    uint16_t ram_end;         /* end of the firmware's static RAM (__heap_start) */
    double status_every_s;    /* --status-every: a "status" line this often */
    avr_cycle_count_t status_cycle, status_sleep;
    double status_next_s;
    long long wall_start_ns;  /* wall time of cycle 0, moved on by dropped lag */
    long long wall_origin_ns; /* wall time at start */
    long long lag_dropped_ns;
} sim_t;

static sim_t sim;

/* --profile: cycles spent at each flash word while the sample interrupt runs */
#define FLASH_WORDS 16384u
static uint32_t *profile;
static const char *profile_path;
static int in_sample_isr;
static int profile_all; /* MOTORID_SIM_PROFILE_ALL=1: every instruction, not only the tick's */

/* --dump NAME:BYTES: the firmware's RAM at exit, for debugging */
#define MAX_DUMPS 8
static const char *dump_names[MAX_DUMPS];
static int n_dumps;
static elf_firmware_t *firmware_elf;
static volatile sig_atomic_t stop_requested;

static long long monotonic_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static unsigned long long cycles_to_us(avr_cycle_count_t c)
{
    return (unsigned long long)(c / (FREQUENCY / 1000000u));
}

/* Keep simulated time on the wall clock. When the simulation falls behind (the machine is
 * busy), the lag is dropped rather than caught up: a burst faster than real time would
 * squeeze device time against the host's wall-clock heartbeats. */
static void pace(void)
{
    long long target = sim.wall_start_ns + (long long)(sim.avr->cycle * (1e9 / FREQUENCY));
    long long now = monotonic_ns();
    if (target > now + 1000000LL) {
        struct timespec ts = {target / 1000000000LL, target % 1000000000LL};
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
    } else if (now - target > 2000000LL) {
        sim.lag_dropped_ns += now - target;
        sim.wall_start_ns += now - target;
    }
}

static void on_sleep(avr_t *avr, avr_cycle_count_t how_long)
{
    (void)avr;
    sim.sleep_cycles += how_long + 1; /* simavr adds one cycle to every sleep */
    pace();
}

/* The level on D6 as the chip drives it: Timer0's compare output while it owns the pin
 * (COM0A1 set), else PORTD6. simavr 1.6 drives the pin from PORTD on every write to PORTD,
 * also while the compare output owns it, so the firmware's direction writes at each tick
 * would cut a PWM pulse short (by up to 1 % of the duty over a 1 ms window). */
static void update_pwm_level(void)
{
    int level = (sim.avr->data[TCCR0A_ADDR] & COM0A1_BIT) ? sim.oc0a_level
                                                          : (sim.avr->data[PORTD_ADDR] & PWM_PORT_BIT) != 0;
    if (level == sim.pwm_level) {
        return;
    }
    avr_cycle_count_t now = sim.avr->cycle;
    if (sim.pwm_level) {
        sim.high_cycles += now - sim.pwm_since;
    }
    sim.pwm_since = now;
    sim.pwm_level = level;
}

static void on_pwm_pin(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    update_pwm_level();
}

static void on_oc0a(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    sim.oc0a_level = value != 0;
    update_pwm_level();
}

static void on_dir1(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    sim.dir1 = value != 0;
}

static void on_dir2(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    sim.dir2 = value != 0;
}

static void on_isr(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    isr_stats_t *st = param;
    if (value) {
        st->start = sim.avr->cycle;
        if (st == &sim.isr_sample) {
            in_sample_isr = 1;
            sim.tick_own_cycles = 0;
        }
        if (sim.trace && st == &sim.isr_sample) {
            fprintf(sim.log, "tick %llu %lld\n", cycles_to_us(sim.avr->cycle), sim.encoder_count);
        }
        return;
    }
    avr_cycle_count_t d = sim.avr->cycle - st->start;
    if (st == &sim.isr_sample) {
        in_sample_isr = 0;
        /* its own cycles: the instructions run with it the innermost interrupt (it lets the
         * UART and the encoder in, main() counts) */
        d = sim.tick_own_cycles;
    }
    if (st->count == 0 || d < st->min) {
        st->min = d;
    }
    if (d > st->max) {
        st->max = d;
    }
    st->total += d;
    st->count++;
}

static void print_isr(const char *name, const isr_stats_t *st)
{
    fprintf(sim.log, "isr %s %llu %llu %llu %.1f\n", name, (unsigned long long)st->count,
            (unsigned long long)st->min, (unsigned long long)st->max,
            st->count ? (double)st->total / (double)st->count : 0.0);
}

/* Quadrature phase of a count: A leads B for positive rotation. Count 0 has both pins high:
 * simavr 1.6 starts polling a low INT pin every cycle while EICRA still holds its reset
 * value (low-level mode) and never stops while the pin stays low, which would slow the
 * simulation to half speed with the shaft at rest. */
static void drive_encoder(long long count)
{
    static const int a_of_phase[4] = {1, 0, 0, 1};
    static const int b_of_phase[4] = {1, 1, 0, 0};
    int phase = (int)(count & 3);
    int a = a_of_phase[phase], b = b_of_phase[phase];
    if (sim.swap_encoder) { /* A and B swapped: the firmware counts the other way */
        int t = a;
        a = b;
        b = t;
    }
    /* simavr 1.6 re-drives a pulled-up input pin to 1 on every PORTD write unless the pin's
     * "external" level is set: keep that level equal to the encoder's output */
    avr_ioport_external_t ext = {.name = 'D', .mask = (1u << 2) | (1u << 3),
                                 .value = (unsigned)((a << 2) | (b << 3))};
    avr_ioctl(sim.avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
    avr_raise_irq(sim.enc_a, (uint32_t)a);
    avr_raise_irq(sim.enc_b, (uint32_t)b);
}

static void log_duty(avr_cycle_count_t now)
{
    long duty = lround(sim.window_signed_high * 256.0 / (double)sim.window_cycles);
    if (!sim.logged_any || duty != sim.last_duty) {
        fprintf(sim.log, "duty %llu %lld %llu %ld\n", cycles_to_us(now), monotonic_ns(),
                cycles_to_us(link_last_rx_cycle()), duty);
        sim.last_duty = duty;
        sim.logged_any = 1;
    }
    sim.window_signed_high = 0;
    sim.window_cycles = 0;
}

/* Publish the pty once the firmware has switched its UART receiver on: a host that writes
 * before that would lose its bytes (as on a real board). */
static void announce_pty(void)
{
    sim.announced = 1;
    printf("pty %s\n", link_pty_name());
    fflush(stdout);
    if (!sim.pty_file) {
        return;
    }
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.tmp", sim.pty_file);
    FILE *f = fopen(tmp, "w");
    if (!f || fprintf(f, "%s\n", link_pty_name()) < 0 || fclose(f) != 0
        || rename(tmp, sim.pty_file) != 0) {
        perror(sim.pty_file);
        _exit(2);
    }
}

static const char *const PARAM_NAMES[6] = {"J", "b", "R", "L", "K1", "K2"};

/* The plant's parameters at simulated time t under the drifts; re-discretised when they
 * changed. force: log them whatever. */
static void apply_drift(int force)
{
    double t = (double)sim.avr->cycle / FREQUENCY;
    double base[6] = {sim.base.J, sim.base.b, sim.base.R, sim.base.L, sim.base.K1, sim.base.K2};
    double v[6];
    memcpy(v, base, sizeof v);
    for (int i = 0; i < sim.n_drifts; i++) {
        const drift_t *d = &sim.drifts[i];
        double f = 1.0;
        if (t >= d->t1) {
            f = d->factor;
        } else if (t >= d->t0) {
            f = 1.0 + (d->factor - 1.0) * (t - d->t0) / (d->t1 - d->t0);
        }
        v[d->param] *= f;
    }
    motor_params_t p = {.J = v[0], .b = v[1], .R = v[2], .L = v[3], .K1 = v[4], .K2 = v[5]};
    if (!force && memcmp(&p, &sim.now, sizeof p) == 0) {
        return;
    }
    int settled = 1; /* every drift at its final value: log it, however soon after the last */
    for (int i = 0; i < sim.n_drifts; i++) {
        settled &= t >= sim.drifts[i].t1 || t < sim.drifts[i].t0;
    }
    if (motor_plant_retune(&sim.plant, &p, (double)sim.step_cycles / FREQUENCY) != 0) {
        fprintf(sim.log, "drift %llu refused: non-physical parameters\n", cycles_to_us(sim.avr->cycle));
        return;
    }
    sim.now = p;
    if (force || settled || t - sim.drift_logged_s >= 1.0) {
        fprintf(sim.log, "drift %llu", cycles_to_us(sim.avr->cycle));
        for (int i = 0; i < 6; i++) {
            fprintf(sim.log, " %s=%.6g", PARAM_NAMES[i], v[i]);
        }
        fprintf(sim.log, "\n");
        sim.drift_logged_s = t;
    }
}

/* Stack bytes the firmware has used so far: RAM below RAMEND no longer painted. */
static long stack_used(void)
{
    if (sim.ram_end == 0) {
        return -1; /* no --ram-end: not measured */
    }
    unsigned addr = sim.ram_end;
    while (addr <= RAMEND && sim.avr->data[addr] == STACK_PAINT) {
        addr++;
    }
    return (long)(RAMEND + 1u - addr);
}

static void log_status(avr_cycle_count_t now)
{
    avr_cycle_count_t cycles = now - sim.status_cycle;
    avr_cycle_count_t slept = sim.sleep_cycles - sim.status_sleep;
    fprintf(sim.log, "status %.3f cpu %.4f stack %ld\n", (double)now / FREQUENCY,
            cycles ? 1.0 - (double)slept / (double)cycles : 0.0, stack_used());
    sim.status_cycle = now;
    sim.status_sleep = sim.sleep_cycles;
    sim.status_next_s += sim.status_every_s;
}

/* xorshift64*, for the sensor's noise */
static double sensor_uniform(void)
{
    uint64_t *r = &sim.sensor.rng;
    *r ^= *r >> 12;
    *r ^= *r << 25;
    *r ^= *r >> 27;
    return (double)((*r * 2685821657736338717ULL) >> 11) * (1.0 / 9007199254740992.0);
}

static double sensor_gaussian(void)
{
    double u1 = sensor_uniform(), u2 = sensor_uniform();
    return sqrt(-2.0 * log(u1 > 0 ? u1 : 1e-300)) * cos(2.0 * M_PI * u2);
}

/* The sample-and-hold closes: the sensor's output for the plant's current now, quantised as
 * the ATmega's ADC does (floor(V 1024 / Vref), at most 1023), is what the conversion will
 * read. simavr 1.6 reads the pin when ADCL is read and scales by 1023 / Vref: the pin is
 * held at the lowest millivolt that simavr turns into that code. */
static avr_cycle_count_t on_adc_hold(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    (void)param;
    sensor_t *s = &sim.sensor;
    s->pending = 0;
    double i = sim.plant.x[0];
    double mv = 0.0;
    if (s->sense != 0) {
        mv = s->zero_mv + s->mv_per_a * (s->sense == 2 ? fabs(i) : i);
        if (s->noise_mv > 0) {
            mv += s->noise_mv * sensor_gaussian();
        }
    }
    if (mv < 0) {
        mv = 0;
    } else if (mv > s->ref_mv) {
        mv = s->ref_mv;
    }
    long code = (long)floor(mv * 1024.0 / s->ref_mv);
    if (code > 1023) {
        code = 1023;
    }
    uint32_t pin_mv = (uint32_t)ceil((double)code * s->ref_mv / 1023.0);
    avr_raise_irq(avr_io_getirq(sim.avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0), pin_mv);
    if (s->log) {
        fprintf(sim.log, "adc %llu %.6f %.3f %ld\n", cycles_to_us(when), i, mv, code);
    }
    return 0;
}

static void on_adc_start(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    if (!sim.sensor.pending) {
        sim.sensor.pending = 1;
        avr_cycle_timer_register(sim.avr, ADC_HOLD_CYCLES, on_adc_hold, NULL);
    }
}

static avr_cycle_count_t on_step(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)param;
    avr_cycle_count_t now = avr->cycle;
    sim.last_step_cycle = now;
    if (sim.pwm_level) {
        sim.high_cycles += now - sim.pwm_since;
        sim.pwm_since = now;
    }
    double high = (double)sim.high_cycles / (double)sim.step_cycles;
    sim.high_cycles = 0;
    if (high > 1.0) {
        high = 1.0;
    }
    int direction = (sim.dir1 && !sim.dir2) ? 1 : ((sim.dir2 && !sim.dir1) ? -1 : 0);
    motor_plant_step(&sim.plant, sim.supply * direction * high);

    /* one encoder transition per sub-step at most, as a real encoder's edges are spaced;
     * the sub-step of a jump has the jump only */
    long long target = (long long)floor(sim.plant.x[2] * sim.counts_per_rad);
    if (sim.jump_cycle && now >= sim.jump_cycle) {
        sim.jump_cycle = 0;
        sim.jumps++;
        sim.encoder_offset += 2;
        drive_encoder(sim.encoder_count + sim.encoder_offset);
    } else if (target != sim.encoder_count) {
        sim.encoder_count += target > sim.encoder_count ? 1 : -1;
        drive_encoder(sim.encoder_count + sim.encoder_offset);
    }

    /* the pty once the firmware's receiver is on; the line's bytes, both ways */
    if (!sim.announced && (++sim.steps & 15u) == 0 && (avr->data[UCSR0B_ADDR] & RXEN0_BIT)) {
        announce_pty();
    }
    link_poll();
    if (sim.n_drifts && (++sim.drift_steps % DRIFT_EVERY_STEPS) == 0) {
        apply_drift(0);
    }
    if (sim.status_every_s > 0 && (double)now / FREQUENCY >= sim.status_next_s) {
        log_status(now);
    }

    sim.window_signed_high += direction * high * (double)sim.step_cycles;
    sim.window_cycles += sim.step_cycles;
    if (sim.window_cycles >= DUTY_WINDOW_CYCLES) {
        log_duty(now);
    }
    return when + sim.step_cycles;
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

/* Data-space address of a variable of the firmware, or 0. LTO may add a ".lto_priv.N"
 * suffix to a static's name. */
static uint16_t firmware_variable(const elf_firmware_t *fw, const char *name)
{
    size_t n = strlen(name);
    for (uint32_t i = 0; i < fw->symbolcount; i++) {
        const avr_symbol_t *sym = fw->symbol[i];
        if (sym->addr >= 0x800000u && sym->addr < 0x810000u && strncmp(sym->symbol, name, n) == 0
            && (sym->symbol[n] == '\0' || sym->symbol[n] == '.')) {
            return (uint16_t)(sym->addr - 0x800000u);
        }
    }
    return 0;
}

static long firmware_u16(uint16_t addr)
{
    if (addr == 0) {
        return -1;
    }
    return (long)(sim.avr->data[addr] | (sim.avr->data[addr + 1] << 8));
}

static void finish(void)
{
    double sim_s = (double)sim.avr->cycle / FREQUENCY;
    double wall_s = (double)(monotonic_ns() - sim.wall_origin_ns) / 1e9;
    print_isr("sample", &sim.isr_sample);
    print_isr("encoder", &sim.isr_encoder);
    print_isr("uart", &sim.isr_uart);
    fprintf(sim.log, "cpu %.4f\n",
            sim.avr->cycle ? 1.0 - (double)sim.sleep_cycles / (double)sim.avr->cycle : 0.0);
    fprintf(sim.log, "time %.6f %.6f %.6f\n", sim_s, wall_s, (double)sim.lag_dropped_ns / 1e9);
    fprintf(sim.log, "uart %lu %lu\n", link_rx_bytes(), link_tx_bytes());
    link_report(sim.log);
    fprintf(sim.log, "stack %ld\n", stack_used());
    fprintf(sim.log, "encoder %lld\n", sim.encoder_count);
    fprintf(sim.log, "quadrature %u %ld\n", sim.jumps, firmware_u16(sim.fw_quadrature_errors));
    fprintf(sim.log, "rx_overflows %ld\n", firmware_u16(sim.fw_rx_overflows));
    fprintf(sim.log, "watchdog 0x%02x\n", sim.avr->data[WDTCSR_ADDR]);
    for (int i = 0; i < n_dumps; i++) {
        char name[128];
        int bytes = 16;
        snprintf(name, sizeof name, "%s", dump_names[i]);
        char *colon = strchr(name, ':');
        if (colon) {
            *colon = 0;
            bytes = atoi(colon + 1);
        }
        uint16_t addr = firmware_variable(firmware_elf, name);
        fprintf(sim.log, "dump %s %04x", name, addr);
        for (int j = 0; addr && j < bytes && addr + j < 0x900; j++) {
            fprintf(sim.log, " %02x", sim.avr->data[addr + j]);
        }
        fprintf(sim.log, "\n");
    }
    fflush(sim.log);
    if (profile) {
        FILE *f = fopen(profile_path, "w");
        if (f) {
            for (unsigned i = 0; i < FLASH_WORDS; i++) {
                if (profile[i]) {
                    fprintf(f, "%04x %u\n", i * 2, profile[i]);
                }
            }
            fclose(f);
        }
    }
    fflush(stdout);
    _exit(0);
}

static void usage(const char *prog)
{
    fprintf(stderr,
            "usage: %s --elf FILE [--pty-file FILE] [--log FILE]\n"
            "  plant:   [--J kg*m^2] [--b N*m*s] [--R ohm] [--L H] [--K1 V*s] [--K2 N*m/A]\n"
            "           [--supply V] [--cpr counts] [--step-us us]\n"
            "           [--drift PARAM=FACTOR@T0[:T1]]... (e.g. b=1.3@60: b +30 %% from 60 s)\n"
            "  sensor:  [--current-sense 0|1|2] [--current-mv-per-a mV] [--current-zero-mv mV]\n"
            "           [--current-ref-mv mV] [--current-noise-mv mV] [--current-seed N]\n"
            "           [--log-current]\n"
            "  encoder: [--encoder-jump s] [--swap-encoder]\n"
            "  link:    [--fault-rate P] [--fault-kinds drop,duplicate,corrupt]\n"
            "           [--fault-direction rx|tx|both] [--fault-seed N] [--fault-from s]\n"
            "           [--fault-until s]\n"
            "           [--drop-block SEQ] [--stall-at SAMPLE]\n"
            "  run:     [--duration s] [--status-every s] [--ram-end ADDR] [--trace]\n"
            "           [--profile FILE]\n"
            "           [--dump NAME:BYTES]\n",
            prog);
    exit(2);
}

/* PARAM=FACTOR@T0[:T1] */
static int parse_drift(const char *spec, drift_t *d)
{
    char name[8];
    double factor, t0, t1 = -1;
    int n = sscanf(spec, "%7[^=]=%lf@%lf:%lf", name, &factor, &t0, &t1);
    if (n < 3 || factor <= 0 || t0 < 0) {
        return -1;
    }
    d->param = -1;
    for (int i = 0; i < 6; i++) {
        if (strcmp(name, PARAM_NAMES[i]) == 0) {
            d->param = i;
        }
    }
    if (d->param < 0 || (n == 4 && t1 <= t0)) {
        return -1;
    }
    d->factor = factor;
    d->t0 = t0;
    d->t1 = n == 4 ? t1 : t0;
    return 0;
}

static unsigned parse_kinds(const char *list)
{
    unsigned kinds = 0;
    char buf[128];
    snprintf(buf, sizeof buf, "%s", list);
    for (char *tok = strtok(buf, ","); tok; tok = strtok(NULL, ",")) {
        kinds |= strcmp(tok, "drop") == 0 ? LINK_DROP
               : strcmp(tok, "duplicate") == 0 ? LINK_DUPLICATE
               : strcmp(tok, "corrupt") == 0 ? LINK_CORRUPT : 0x100u;
    }
    return kinds;
}

int main(int argc, char **argv)
{
    /* a small geared hobby motor; the paper's motor is far too slow for kHz sampling */
    motor_params_t p = {.J = 2e-5, .b = 1e-5, .R = 2.0, .L = 2e-3, .K1 = 0.05, .K2 = 0.05};
    const char *elf = NULL, *pty_file = NULL, *log_path = NULL;
    double cpr = 1200, step_us = 4, duration = 0, jump_s = -1;
    sim.supply = 12.0;
    sim.sensor = (sensor_t){.sense = 0, .mv_per_a = 185, .zero_mv = 2500, .ref_mv = 5000,
                            .noise_mv = 0, .rng = 0x853C49E6748FEA9BULL};
    link_faults_t faults = {.rate = 0, .kinds = LINK_DROP | LINK_DUPLICATE | LINK_CORRUPT,
                            .directions = LINK_RX | LINK_TX, .seed = 1, .drop_seq = -1,
                            .stall_at = -1};
    int bad = 0;
    static const struct option options[] = {
        {"elf", required_argument, 0, 'e'}, {"pty-file", required_argument, 0, 'p'},
        {"log", required_argument, 0, 'l'}, {"J", required_argument, 0, 'J'},
        {"b", required_argument, 0, 'b'}, {"R", required_argument, 0, 'R'},
        {"L", required_argument, 0, 'L'}, {"K1", required_argument, 0, '1'},
        {"K2", required_argument, 0, '2'}, {"supply", required_argument, 0, 's'},
        {"cpr", required_argument, 0, 'c'}, {"step-us", required_argument, 0, 'h'},
        {"duration", required_argument, 0, 'd'}, {"trace", no_argument, 0, 't'},
        {"encoder-jump", required_argument, 0, 'j'},
        {"profile", required_argument, 0, 'P'},
        {"dump", required_argument, 0, 'D'},
        {"drift", required_argument, 0, 'F'},
        {"swap-encoder", no_argument, 0, 'w'},
        {"current-sense", required_argument, 0, 1000},
        {"current-mv-per-a", required_argument, 0, 1001},
        {"current-zero-mv", required_argument, 0, 1002},
        {"current-ref-mv", required_argument, 0, 1003},
        {"current-noise-mv", required_argument, 0, 1004},
        {"current-seed", required_argument, 0, 1005},
        {"log-current", no_argument, 0, 1006},
        {"fault-rate", required_argument, 0, 1010},
        {"fault-kinds", required_argument, 0, 1011},
        {"fault-direction", required_argument, 0, 1012},
        {"fault-seed", required_argument, 0, 1013},
        {"fault-from", required_argument, 0, 1016},
        {"fault-until", required_argument, 0, 1017},
        {"drop-block", required_argument, 0, 1014},
        {"stall-at", required_argument, 0, 1015},
        {"status-every", required_argument, 0, 1020},
        {"ram-end", required_argument, 0, 1021},
        {0, 0, 0, 0},
    };
    int opt;
    while ((opt = getopt_long(argc, argv, "", options, NULL)) != -1) {
        switch (opt) {
        case 'e': elf = optarg; break;
        case 'p': pty_file = optarg; break;
        case 'l': log_path = optarg; break;
        case 'J': p.J = atof(optarg); break;
        case 'b': p.b = atof(optarg); break;
        case 'R': p.R = atof(optarg); break;
        case 'L': p.L = atof(optarg); break;
        case '1': p.K1 = atof(optarg); break;
        case '2': p.K2 = atof(optarg); break;
        case 's': sim.supply = atof(optarg); break;
        case 'c': cpr = atof(optarg); break;
        case 'h': step_us = atof(optarg); break;
        case 'd': duration = atof(optarg); break;
        case 't': sim.trace = 1; break;
        case 'j': jump_s = atof(optarg); break;
        case 'P': profile_path = optarg; break;
        case 'D':
            if (n_dumps < MAX_DUMPS) {
                dump_names[n_dumps++] = optarg;
            }
            break;
        case 'F':
            if (sim.n_drifts == MAX_DRIFTS || parse_drift(optarg, &sim.drifts[sim.n_drifts]) != 0) {
                fprintf(stderr, "uno-sim: --drift %s: expected PARAM=FACTOR@T0[:T1] with PARAM "
                                "one of J b R L K1 K2, FACTOR > 0, T1 > T0 (at most %d)\n",
                        optarg, MAX_DRIFTS);
                return 2;
            }
            sim.n_drifts++;
            break;
        case 'w': sim.swap_encoder = 1; break;
        case 1000: sim.sensor.sense = atoi(optarg); break;
        case 1001: sim.sensor.mv_per_a = atof(optarg); break;
        case 1002: sim.sensor.zero_mv = atof(optarg); break;
        case 1003: sim.sensor.ref_mv = atof(optarg); break;
        case 1004: sim.sensor.noise_mv = atof(optarg); break;
        case 1005: sim.sensor.rng = strtoull(optarg, NULL, 0) * 0x9E3779B97F4A7C15ULL + 1; break;
        case 1006: sim.sensor.log = 1; break;
        case 1010: faults.rate = atof(optarg); break;
        case 1011: faults.kinds = parse_kinds(optarg); break;
        case 1012:
            faults.directions = strcmp(optarg, "rx") == 0 ? LINK_RX
                              : strcmp(optarg, "tx") == 0 ? LINK_TX
                              : strcmp(optarg, "both") == 0 ? LINK_RX | LINK_TX : 0;
            break;
        case 1013: faults.seed = strtoull(optarg, NULL, 0); break;
        case 1016: faults.from_s = atof(optarg); break;
        case 1017: faults.until_s = atof(optarg); break;
        case 1014: faults.drop_seq = atol(optarg); break;
        case 1015: faults.stall_at = atoll(optarg); break;
        case 1020: sim.status_every_s = atof(optarg); break;
        case 1021: sim.ram_end = (uint16_t)(strtoul(optarg, NULL, 0) & 0xFFFFu); break;
        default: usage(argv[0]);
        }
    }
    if (!elf) {
        usage(argv[0]);
    }
    bad |= sim.sensor.sense < 0 || sim.sensor.sense > 2 || sim.sensor.ref_mv < 1023
           || sim.sensor.mv_per_a <= 0 || sim.sensor.noise_mv < 0;
    bad |= faults.rate < 0 || faults.rate > 1 || faults.kinds == 0 || faults.kinds > 7
           || faults.directions == 0 || faults.drop_seq > 65535
           || (sim.ram_end && (sim.ram_end < 0x100 || sim.ram_end > RAMEND));
    if (bad) {
        fprintf(stderr, "uno-sim: need --current-sense 0..2, --current-ref-mv >= 1023, "
                        "--current-mv-per-a > 0, --current-noise-mv >= 0, --fault-rate 0..1, "
                        "--fault-kinds of drop,duplicate,corrupt, --fault-direction rx|tx|both, "
                        "--drop-block 0..65535, --ram-end 0x100..0x8ff\n");
        return 2;
    }
    sim.step_cycles = (avr_cycle_count_t)llround(step_us * FREQUENCY / 1e6);
    if (sim.step_cycles < 16 || cpr < 1 || sim.supply <= 0
        || motor_plant_init(&sim.plant, &p, (double)sim.step_cycles / FREQUENCY) != 0) {
        fprintf(stderr, "uno-sim: need J, R, L, K2 > 0, b, K1 >= 0, supply > 0, cpr >= 1 and "
                        "--step-us >= 1\n");
        return 2;
    }
    sim.counts_per_rad = cpr / (2.0 * M_PI);
    sim.base = sim.now = p;
    if (jump_s >= 0) {
        /* at least one sub-step in: cycle 0 means no jump */
        sim.jump_cycle = (avr_cycle_count_t)llround(jump_s * FREQUENCY);
        if (sim.jump_cycle < sim.step_cycles) {
            sim.jump_cycle = sim.step_cycles;
        }
    }
    if (profile_path) {
        profile = calloc(FLASH_WORDS, sizeof *profile);
        profile_all = getenv("MOTORID_SIM_PROFILE_ALL") != NULL;
    }
    sim.log = log_path ? fopen(log_path, "w") : stderr;
    if (!sim.log) {
        perror(log_path);
        return 2;
    }
    setvbuf(sim.log, NULL, _IOLBF, 0);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "uno-sim: cannot read firmware %s (build it with make -C firmware)\n", elf);
        return 2;
    }
    strcpy(fw.mmcu, "atmega328p");
    firmware_elf = &fw;
    sim.fw_quadrature_errors = firmware_variable(&fw, "quadrature_errors");
    sim.fw_rx_overflows = firmware_variable(&fw, "rx_overflows");
    fw.frequency = FREQUENCY;
    avr_t *avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) {
        fprintf(stderr, "uno-sim: simavr has no atmega328p\n");
        return 2;
    }
    sim.avr = avr;
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->frequency = FREQUENCY;
    avr->sleep = on_sleep;

    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 6), on_pwm_pin, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('0'), TIMER_IRQ_OUT_COMP),
                            on_oc0a, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 7), on_dir1, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0), on_dir2, NULL);
    sim.enc_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
    sim.enc_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 3);
    drive_encoder(0);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, TIMER1_COMPA_VECTOR) + AVR_INT_IRQ_RUNNING,
                            on_isr, &sim.isr_sample);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, INT0_VECTOR) + AVR_INT_IRQ_RUNNING, on_isr,
                            &sim.isr_encoder);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, INT1_VECTOR) + AVR_INT_IRQ_RUNNING, on_isr,
                            &sim.isr_encoder);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, USART_RX_VECTOR) + AVR_INT_IRQ_RUNNING,
                            on_isr, &sim.isr_uart);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, USART_UDRE_VECTOR) + AVR_INT_IRQ_RUNNING,
                            on_isr, &sim.isr_uart);
    if (link_init(avr, &faults, sim.log, sim.trace) != 0) {
        perror("uno-sim: the pty");
        return 2;
    }

    /* the current sensor on A0, its ADC referred to AVcc */
    avr->avcc = (uint32_t)lround(sim.sensor.ref_mv);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                            on_adc_start, NULL);

    /* paint the RAM above the firmware's variables (--ram-end, the ELF's _end): the stack's
     * depth shows at the end */
    for (unsigned a = sim.ram_end; sim.ram_end && a <= RAMEND; a++) {
        avr->data[a] = STACK_PAINT;
    }
    if (sim.n_drifts) {
        apply_drift(1);
    }
    sim.status_next_s = sim.status_every_s;

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);

    sim.wall_start_ns = sim.wall_origin_ns = monotonic_ns();
    avr_cycle_timer_register(avr, sim.step_cycles, on_step, NULL);

    sim.pty_file = pty_file;

    avr_cycle_count_t end = duration > 0 ? (avr_cycle_count_t)(duration * FREQUENCY) : 0;
    unsigned long iterations = 0;
    while (!stop_requested) {
        avr_flashaddr_t pc = avr->pc;
        avr_cycle_count_t before = avr->cycle;
        const avr_int_table_t *ints = &avr->interrupts;
        int tick_innermost = ints->running_ptr > 0
                             && ints->running[ints->running_ptr - 1]->vector == TIMER1_COMPA_VECTOR;
        int inside = tick_innermost || profile_all;
        int state = avr_run(avr);
        if (tick_innermost) {
            sim.tick_own_cycles += avr->cycle - before;
        }
        if (profile && inside && pc / 2 < FLASH_WORDS) {
            profile[pc / 2] += (uint32_t)(avr->cycle - before);
        }
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(sim.log, "cpu stopped state %d\n", state);
            break;
        }
        if ((++iterations & 4095u) == 0) {
            pace();
            if (avr->cycle - sim.last_step_cycle > 16 * sim.step_cycles) {
                /* a watchdog reset clears cycle timers: the motor keeps turning */
                fprintf(sim.log, "reset %llu\n", cycles_to_us(avr->cycle));
                sim.last_step_cycle = avr->cycle;
                avr_cycle_timer_register(avr, sim.step_cycles, on_step, NULL);
            }
        }
        if (end && avr->cycle >= end) {
            break;
        }
    }
    finish();
    return 0;
}
